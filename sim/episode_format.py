"""The on-disk format of an episode: one zarr v3 group, arrays chunked along time (axis 0).

Layout of ``ep_000012.zarr``::

    zarr.json                  group attrs: schema_version, frame_count, complete, arrays (key -> shape,
                               dtype), and the caller's attrs (task, seed, success, ...)
    cameras/left/rgb           (T, H, W, 3) uint8, one frame per chunk
    cameras/left/depth_mm      (T, H, W) uint16, one frame per chunk
    cameras/left/K             (T, 3, 3) float64, 64 frames per chunk
    o_robot, action, time, ... (T, ...) 64 frames per chunk

Writing happens in ``ep_000012.zarr.partial``, renamed onto the final name by ``EpisodeWriter.finalize``
(``sim/episode_writer.py``). Every store key is written as temp file + ``os.replace``, and a frame is committed
by rewriting the group's ``frame_count`` only after all of its arrays are written, so a killed writer loses at
most the frame it was writing; ``recover_partial`` (``sim/episode_recovery.py``) truncates such a group to its
committed frames and renames it. Arrays grow in blocks of ``CAPACITY_BLOCK_FRAMES`` frames, so a ``.partial``
may be longer than ``frame_count``; readers (``sim/episode_reader.py``) never look past ``frame_count``.
"""

from __future__ import annotations

import asyncio
import fcntl
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import zarr
from zarr.core.buffer import Buffer
from zarr.storage import LocalStore

from sim.atomic_io import atomic_write_bytes, fsync_dir

SCHEMA_VERSION = 2  # 2: small arrays packed by dtype (version 1 episodes are still read)
PARTIAL_SUFFIX = ".partial"
CORRUPT_SUFFIX = ".corrupt"
CAPACITY_BLOCK_FRAMES = 64  # arrays grow by this many frames at a time
SMALL_CHUNK_FRAMES = 64  # frames per chunk for small per-frame arrays (poses, actions, time)
IMAGE_MIN_BYTES = 1024  # per-frame size from which an array is stored one frame per chunk
LOCK_NAME = ".writer.lock"
RESERVED_ATTRS = frozenset({"schema_version", "frame_count", "complete", "recovered", "arrays", "packed"})
PACKED_PREFIX = "_packed"  # small per-frame arrays of one dtype share one physical array (one write per frame)


class EpisodeFormatError(ValueError):
    """The path is not an episode group, or its metadata cannot be read."""


class EpisodeBusyError(RuntimeError):
    """A live writer holds the partial episode (its lock is taken)."""


@dataclass(frozen=True)
class ArraySpec:
    """Shape and dtype of one frame of an array, as stored in the group's ``arrays`` attribute."""

    shape: tuple[int, ...]  # of one frame
    dtype: np.dtype[Any]

    def to_json(self) -> dict[str, Any]:
        return {"shape": list(self.shape), "dtype": self.dtype.str}

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> ArraySpec:
        return cls(tuple(int(n) for n in obj["shape"]), np.dtype(obj["dtype"]))


class AtomicLocalStore(LocalStore):
    """LocalStore writing every key as temp file + ``os.replace`` (no fsync), whatever zarr's version."""

    async def set(self, key: str, value: Buffer) -> None:
        self._check_writable()
        await asyncio.to_thread(self._put, key, value)

    def set_sync(self, key: str, value: Buffer) -> None:
        self._check_writable()
        self._put(key, value)

    def _put(self, key: str, value: Buffer) -> None:
        path = self.root / key
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, value.as_buffer_like(), fsync=False)


def partial_path_for(final_path: Path) -> Path:
    """The temporary name an episode is written under: ``<final_path>.partial``."""
    return final_path.with_name(final_path.name + PARTIAL_SUFFIX)


def _frames_per_chunk(spec: ArraySpec) -> int:
    frame_bytes = int(np.prod(spec.shape, dtype=np.int64)) * spec.dtype.itemsize
    return 1 if frame_bytes >= IMAGE_MIN_BYTES else SMALL_CHUNK_FRAMES


def _packed_key(dtype: np.dtype[Any]) -> str:
    return f"{PACKED_PREFIX}/{dtype.name}"


def pack_layout(specs: Mapping[str, ArraySpec]) -> dict[str, tuple[str, int, int]]:
    """Where each small array lives: key -> (packed array, offset, size), in a fixed order."""
    layout: dict[str, tuple[str, int, int]] = {}
    used: dict[str, int] = {}
    for key in sorted(specs):
        spec = specs[key]
        if _frames_per_chunk(spec) == 1:
            continue
        physical = _packed_key(spec.dtype)
        size = int(np.prod(spec.shape, dtype=np.int64))
        layout[key] = (physical, used.get(physical, 0), size)
        used[physical] = used.get(physical, 0) + size
    return layout


def physical_specs(attrs: Mapping[str, Any], specs: Mapping[str, ArraySpec]) -> dict[str, ArraySpec]:
    """The zarr arrays an episode is stored in: images as themselves, small arrays packed by dtype."""
    packed = {k: tuple(v) for k, v in dict(attrs.get("packed", {})).items()}
    out = {key: spec for key, spec in specs.items() if key not in packed}
    widths: dict[str, int] = {}
    for key, (physical, offset, size) in packed.items():
        widths[physical] = max(widths.get(physical, 0), int(offset) + int(size))
        out[physical] = ArraySpec((widths[physical],), specs[key].dtype)
    return out


def open_group(path: Path, *, writable: bool) -> tuple[zarr.Group, dict[str, Any], dict[str, ArraySpec]]:
    """Open an episode group; raises EpisodeFormatError when it is not one."""
    store = AtomicLocalStore(path) if writable else LocalStore(path, read_only=True)
    try:
        group = zarr.open_group(store, mode="r+" if writable else "r", zarr_format=3)
        attrs: dict[str, Any] = dict(group.attrs)
        if "schema_version" not in attrs:
            raise EpisodeFormatError(f"{path} is a zarr group but not an episode (no schema_version)")
        version = attrs["schema_version"]
        if not isinstance(version, int) or not 1 <= version <= SCHEMA_VERSION:
            raise EpisodeFormatError(f"{path}: schema_version {version!r}, this code reads 1..{SCHEMA_VERSION}")
        specs = {key: ArraySpec.from_json(obj) for key, obj in dict(attrs.get("arrays", {})).items()}
        int(attrs.get("frame_count", 0))
    except EpisodeFormatError:
        raise
    except (ValueError, KeyError, TypeError, OSError) as e:
        raise EpisodeFormatError(f"{path} is not a readable episode: {type(e).__name__}: {e}") from e
    return group, attrs, specs


def fsync_tree(root: Path) -> None:
    """Flush every file under ``root`` and every folder's entries to disk."""
    for folder, _dirs, files in os.walk(root):
        for name in files:
            fd = os.open(os.path.join(folder, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(folder)


def take_writer_lock(folder: Path) -> IO[bytes]:
    """Hold an exclusive flock on ``folder/LOCK_NAME``; the kernel drops it when the process dies."""
    f = open(folder / LOCK_NAME, "ab")  # noqa: SIM115 (held for the writer's lifetime)
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise EpisodeBusyError(f"{folder} is being written by a live process") from None
    return f
