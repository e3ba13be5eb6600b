"""Episode store: one zarr v3 group per episode, arrays chunked along time (axis 0).

Layout of ``ep_000012.zarr``::

    zarr.json                  group attrs: schema_version, frame_count, complete, arrays (key -> shape,
                               dtype), and the caller's attrs (task, seed, success, ...)
    cameras/left/rgb           (T, H, W, 3) uint8, one frame per chunk
    cameras/left/depth_mm      (T, H, W) uint16, one frame per chunk
    cameras/left/K             (T, 3, 3) float64, 64 frames per chunk
    o_robot, action, time, ... (T, ...) 64 frames per chunk

Writing happens in ``ep_000012.zarr.partial``, renamed onto the final name by ``finalize``. Every store key
is written as temp file + ``os.replace``, and a frame is committed by rewriting the group's ``frame_count``
only after all of its arrays are written, so a killed writer loses at most the frame it was writing;
``recover_partial`` truncates such a group to its committed frames and renames it. Arrays grow in blocks of
``CAPACITY_BLOCK_FRAMES`` frames, so a ``.partial`` may be longer than ``frame_count``; readers never look
past ``frame_count``.
"""

from __future__ import annotations

import asyncio
import fcntl
import itertools
import json
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

import numpy as np
import numpy.typing as npt
import zarr
from zarr.core.buffer import Buffer
from zarr.core.sync import sync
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

FrameValue = npt.ArrayLike  # np.ndarray, scalar or nested sequence
Frame = Mapping[str, FrameValue]


class EpisodeFormatError(ValueError):
    """The path is not an episode group, or its metadata cannot be read."""


class EpisodeBusyError(RuntimeError):
    """A live writer holds the partial episode (its lock is taken)."""


@dataclass(frozen=True)
class CameraGeometry:
    """Intrinsics and pose of one camera at one frame."""

    K: np.ndarray  # (3, 3)
    X_WC: np.ndarray  # (4, 4) pose of camera C in world W


@dataclass(frozen=True)
class _ArraySpec:
    shape: tuple[int, ...]  # of one frame
    dtype: np.dtype[Any]

    def to_json(self) -> dict[str, Any]:
        return {"shape": list(self.shape), "dtype": self.dtype.str}

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> _ArraySpec:
        return cls(tuple(int(n) for n in obj["shape"]), np.dtype(obj["dtype"]))


class _AtomicLocalStore(LocalStore):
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


def _check_attrs(attrs: Mapping[str, Any] | None) -> dict[str, Any]:
    attrs = dict(attrs or {})
    clash = sorted(RESERVED_ATTRS & attrs.keys())
    if clash:
        raise ValueError(f"episode attrs {clash} are reserved for the store")
    try:
        json.dumps(attrs)
    except TypeError as e:
        raise ValueError(f"episode attrs must be JSON-serializable: {e}") from e
    return attrs


def _check_key(key: str) -> None:
    parts = key.split("/")
    if parts[0] == PACKED_PREFIX:
        raise ValueError(f"frame key {key!r}: {PACKED_PREFIX!r} is reserved for the store")
    if not key or any(not p or p.startswith(".") or p == "zarr.json" for p in parts):
        raise ValueError(
            f"frame key {key!r}: names between slashes must be non-empty, not start with '.', not be zarr.json"
        )


def _as_frame_array(key: str, value: Any, spec: _ArraySpec | None) -> np.ndarray:
    """Convert one frame value, checking it against ``spec`` (None for the first frame)."""
    arr = np.asarray(value)
    if arr.dtype.kind in "OUSVMm":
        raise ValueError(f"frame key {key!r}: dtype {arr.dtype} cannot be stored, use a numeric or bool array")
    if spec is None:
        return arr
    if arr.shape != spec.shape:
        raise ValueError(f"frame key {key!r}: shape {arr.shape}, the episode's frames have {spec.shape}")
    if arr.dtype != spec.dtype:
        # Python scalars cast by value (3 fits int16); arrays by type, as numpy's "safe" casting.
        source = np.min_scalar_type(value) if isinstance(value, bool | int | float) else arr.dtype
        if not np.can_cast(source, spec.dtype, casting="safe"):
            raise ValueError(f"frame key {key!r}: dtype {arr.dtype} cannot be cast safely to {spec.dtype}")
        arr = arr.astype(spec.dtype)
    return arr


def _frames_per_chunk(spec: _ArraySpec) -> int:
    frame_bytes = int(np.prod(spec.shape, dtype=np.int64)) * spec.dtype.itemsize
    return 1 if frame_bytes >= IMAGE_MIN_BYTES else SMALL_CHUNK_FRAMES


def _packed_key(dtype: np.dtype[Any]) -> str:
    return f"{PACKED_PREFIX}/{dtype.name}"


def pack_layout(specs: Mapping[str, _ArraySpec]) -> dict[str, tuple[str, int, int]]:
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


def physical_specs(attrs: Mapping[str, Any], specs: Mapping[str, _ArraySpec]) -> dict[str, _ArraySpec]:
    """The zarr arrays an episode is stored in: images as themselves, small arrays packed by dtype."""
    packed = {k: tuple(v) for k, v in dict(attrs.get("packed", {})).items()}
    out = {key: spec for key, spec in specs.items() if key not in packed}
    widths: dict[str, int] = {}
    for key, (physical, offset, size) in packed.items():
        widths[physical] = max(widths.get(physical, 0), int(offset) + int(size))
        out[physical] = _ArraySpec((widths[physical],), specs[key].dtype)
    return out


def fsync_tree(root: Path) -> None:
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


class EpisodeWriter:
    """Appends frames to a new episode in ``<final_path>.partial``; ``finalize`` renames it to ``final_path``.

    As a context manager it finalizes on a clean exit (or discards the episode if it has no frames) and
    aborts, deleting the partial, when the block raises.
    """

    def __init__(self, final_path: Path, group: zarr.Group, lock: IO[bytes]) -> None:
        """Use ``EpisodeWriter.create``."""
        self.final_path = final_path
        self.path = partial_path_for(final_path)
        self._group = group
        self._lock: IO[bytes] | None = lock
        self._specs: dict[str, _ArraySpec] = {}
        self._layout: dict[str, tuple[str, int, int]] = {}
        self._physical: dict[str, _ArraySpec] = {}
        self._arrays: dict[str, zarr.AsyncArray[Any]] = {}
        self._frame_count = 0
        self._capacity = 0

    @classmethod
    def create(cls, final_path: str | os.PathLike[str], attrs: Mapping[str, Any] | None = None) -> EpisodeWriter:
        """Start a new episode; raises FileExistsError if the final or partial path already exists.

        Args:
            attrs: JSON-serializable episode attributes (task, seed, ...), stored on the group.
        """
        final_path = Path(final_path)
        user_attrs = _check_attrs(attrs)
        partial = partial_path_for(final_path)
        if final_path.exists():
            raise FileExistsError(f"episode {final_path} already exists")
        partial.parent.mkdir(parents=True, exist_ok=True)
        partial.mkdir()  # claims the name: raises FileExistsError if another writer has it
        lock = take_writer_lock(partial)
        group_attrs = {"schema_version": SCHEMA_VERSION, "frame_count": 0, "complete": False, **user_attrs}
        try:
            # mode "a": the folder is ours (mkdir above) but not empty, it holds the lock.
            group = zarr.open_group(_AtomicLocalStore(partial), mode="a", zarr_format=3, attributes=group_attrs)
        except BaseException:
            lock.close()
            shutil.rmtree(partial)
            raise
        return cls(final_path, group, lock)

    @property
    def frame_count(self) -> int:
        """Number of committed frames."""
        return self._frame_count

    def __len__(self) -> int:
        return self._frame_count

    def append(self, frame: Frame) -> int:
        """Write one frame and commit it; returns the new frame count.

        The first frame fixes the keys, per-frame shapes and dtypes. A later frame that differs (missing or
        extra key, other shape, dtype not safely castable) raises ValueError naming the key, writing nothing.
        """
        self._check_open()
        values = self._validate(frame)
        if not self._specs:
            self._define_arrays(values)
        index = self._frame_count
        if index >= self._capacity:
            self._resize(self._capacity + CAPACITY_BLOCK_FRAMES)
        sync(self._write_frame(index, self._physical_values(values)))
        commit: dict[str, Any] = {"frame_count": index + 1}
        if index == 0:
            commit["arrays"] = {key: spec.to_json() for key, spec in self._specs.items()}
            commit["packed"] = {key: list(place) for key, place in self._layout.items()}
        self._group.update_attributes(commit)  # the commit point: one atomic rewrite of zarr.json
        self._frame_count = index + 1
        return self._frame_count

    def finalize(self, extra_attrs: Mapping[str, Any] | None = None, *, fsync: bool = True) -> Path:
        """Trim arrays to the frame count, mark the episode complete and rename it to its final path.

        Args:
            extra_attrs: attributes known only at the end (success, duration_s, ...).
            fsync: flush every file to disk before the rename, so a finalized episode survives a power cut.
        """
        self._check_open()
        user_attrs = _check_attrs(extra_attrs)
        if self._frame_count == 0:
            raise ValueError(f"episode {self.final_path} has no frames to finalize; call abort()")
        if self.final_path.exists():
            raise FileExistsError(f"episode {self.final_path} already exists")
        self._resize(self._frame_count)
        self._group.update_attributes({**user_attrs, "frame_count": self._frame_count, "complete": True})
        if fsync:
            fsync_tree(self.path)
        # Renamed while the lock is held, so recovery never sees this partial as abandoned.
        os.rename(self.path, self.final_path)
        self._release_lock(self.final_path)
        if fsync:
            fsync_dir(self.final_path.parent)
        return self.final_path

    def abort(self) -> None:
        """Discard the episode: delete the partial group. Does nothing once finalized or aborted."""
        if self._lock is None:
            return
        self._release_lock(self.path)
        shutil.rmtree(self.path)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._lock is None:
            return
        if exc_type is None and self._frame_count > 0:
            self.finalize()
        else:
            self.abort()

    def _check_open(self) -> None:
        if self._lock is None:
            raise RuntimeError(f"episode writer for {self.final_path} is already finalized or aborted")

    def _release_lock(self, folder: Path) -> None:
        assert self._lock is not None
        (folder / LOCK_NAME).unlink(missing_ok=True)
        self._lock.close()
        self._lock = None

    def _validate(self, frame: Frame) -> dict[str, np.ndarray]:
        if not self._specs:
            if not frame:
                raise ValueError("the first frame has no keys")
            for key in frame:
                _check_key(key)
            keys = sorted(frame)
            for a, b in itertools.pairwise(keys):
                if b.startswith(a + "/"):
                    raise ValueError(f"frame key {a!r} is both an array and the group of {b!r}")
            return {key: _as_frame_array(key, value, None) for key, value in frame.items()}
        missing = sorted(self._specs.keys() - frame.keys())
        extra = sorted(frame.keys() - self._specs.keys())
        if missing or extra:
            raise ValueError(f"frame keys differ from the first frame's: missing {missing}, unexpected {extra}")
        return {key: _as_frame_array(key, frame[key], spec) for key, spec in self._specs.items()}

    def _define_arrays(self, values: Mapping[str, np.ndarray]) -> None:
        specs = {key: _ArraySpec(value.shape, value.dtype) for key, value in values.items()}
        self._layout = pack_layout(specs)
        physical = physical_specs({"packed": self._layout}, specs)
        arrays = {
            key: self._group.create_array(
                key,
                shape=(0, *spec.shape),
                dtype=spec.dtype,
                chunks=(1 if key in specs else SMALL_CHUNK_FRAMES, *spec.shape),
                fill_value=0,
                config={"write_empty_chunks": True},
                overwrite=True,  # a retry after a failed first append
            ).async_array
            for key, spec in physical.items()
        }
        self._specs, self._arrays, self._physical = specs, arrays, physical

    def _physical_values(self, values: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {key: value for key, value in values.items() if key not in self._layout}
        rows = {key: np.empty(spec.shape, spec.dtype) for key, spec in self._physical.items() if key not in self._specs}
        for key, (physical, offset, size) in self._layout.items():
            rows[physical][offset : offset + size] = values[key].reshape(-1)
        return {**out, **rows}

    def _resize(self, frames: int) -> None:
        async def resize_all() -> None:
            await asyncio.gather(*(a.resize((frames, *a.shape[1:])) for a in self._arrays.values()))

        sync(resize_all())
        self._capacity = frames

    async def _write_frame(self, index: int, values: Mapping[str, np.ndarray]) -> None:
        await asyncio.gather(*(self._arrays[key].setitem(index, value) for key, value in values.items()))


def remove_leftovers(final_path: Path) -> None:
    """Delete what a killed writer left of an episode that is about to be recorded again (final and partial)."""
    for leftover in (final_path, partial_path_for(final_path)):
        if leftover.exists():
            shutil.rmtree(leftover)


def write_episode(
    final_path: str | os.PathLike[str], frames: Iterable[Frame], attrs: Mapping[str, Any] | None = None
) -> Path:
    """Write a whole episode from an iterable of frames; returns the final path."""
    with EpisodeWriter.create(final_path, attrs) as writer:
        for frame in frames:
            writer.append(frame)
        if writer.frame_count == 0:
            raise ValueError(f"episode {final_path}: no frames given")
        return writer.finalize()


def open_group(path: Path, *, writable: bool) -> tuple[zarr.Group, dict[str, Any], dict[str, _ArraySpec]]:
    """Open an episode group; raises EpisodeFormatError when it is not one."""
    store = _AtomicLocalStore(path) if writable else LocalStore(path, read_only=True)
    try:
        group = zarr.open_group(store, mode="r+" if writable else "r", zarr_format=3)
        attrs: dict[str, Any] = dict(group.attrs)
        if "schema_version" not in attrs:
            raise EpisodeFormatError(f"{path} is a zarr group but not an episode (no schema_version)")
        version = attrs["schema_version"]
        if not isinstance(version, int) or not 1 <= version <= SCHEMA_VERSION:
            raise EpisodeFormatError(f"{path}: schema_version {version!r}, this code reads 1..{SCHEMA_VERSION}")
        specs = {key: _ArraySpec.from_json(obj) for key, obj in dict(attrs.get("arrays", {})).items()}
        int(attrs.get("frame_count", 0))
    except EpisodeFormatError:
        raise
    except (ValueError, KeyError, TypeError, OSError) as e:
        raise EpisodeFormatError(f"{path} is not a readable episode: {type(e).__name__}: {e}") from e
    return group, attrs, specs


class EpisodeReader:
    """Read-only view of one episode, finalized or still being written (a ``.partial``: committed frames)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        """Open ``path``; FileNotFoundError if it is missing, EpisodeFormatError if it is not an episode."""
        self.path = Path(path)
        if not self.path.is_dir():
            raise FileNotFoundError(f"no episode at {self.path}")
        self.refresh()

    def refresh(self) -> None:
        """Re-read the metadata, e.g. to see frames committed since a partial episode was opened."""
        self._group, self._attrs, self._specs = open_group(self.path, writable=False)
        self._frame_count = int(self._attrs.get("frame_count", 0))
        self._packed = {k: (str(v[0]), int(v[1]), int(v[2])) for k, v in dict(self._attrs.get("packed", {})).items()}
        self._arrays: dict[str, zarr.AsyncArray[Any]] = {}

    @property
    def frame_count(self) -> int:
        """Number of committed frames."""
        return self._frame_count

    def __len__(self) -> int:
        return self._frame_count

    @property
    def attrs(self) -> dict[str, Any]:
        """Group attributes: the store's (schema_version, frame_count, complete, ...) and the writer's."""
        return dict(self._attrs)

    def keys(self) -> list[str]:
        """All array paths, e.g. ``["action", "cameras/left/K", ...]``, sorted."""
        return sorted(self._specs)

    def array(self, key: str) -> np.ndarray:
        """All committed frames of one array, shape ``(frame_count, *frame_shape)``."""
        if key not in self._specs:
            raise KeyError(f"episode {self.path} has no array {key!r}")
        if key in self._packed:
            physical, offset, size = self._packed[key]
            rows = np.asarray(
                sync(self._zarr(physical).getitem((slice(0, self._frame_count), slice(offset, offset + size))))
            )
            return rows.reshape(self._frame_count, *self._specs[key].shape)
        return np.asarray(sync(self._zarr(key).getitem(slice(0, self._frame_count))))

    def frame(self, index: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Frame ``index`` (negative counts from the end) as ``{key: value}``, all keys or only ``keys``."""
        if not -self._frame_count <= index < self._frame_count:
            raise IndexError(f"frame {index} out of range for episode {self.path} with {self._frame_count} frames")
        index %= self._frame_count
        keys = self.keys() if keys is None else list(keys)
        for key in keys:
            if key not in self._specs:
                raise KeyError(f"episode {self.path} has no array {key!r}")
        physical = sorted({self._packed[k][0] if k in self._packed else k for k in keys})
        arrays = [self._zarr(key) for key in physical]  # opened here: zarr's sync API cannot run inside the loop

        async def read_all() -> list[Any]:
            return await asyncio.gather(*(array.getitem(index) for array in arrays))

        rows = {key: np.asarray(value) for key, value in zip(physical, sync(read_all()), strict=True)}
        out = {}
        for key in keys:
            if key in self._packed:
                name, offset, size = self._packed[key]
                out[key] = rows[name][offset : offset + size].reshape(self._specs[key].shape).copy()
            else:
                out[key] = rows[key]
        return out

    def camera_names(self) -> list[str]:
        """Names of the cameras, i.e. of the groups under ``cameras/``."""
        return sorted({key.split("/")[1] for key in self._specs if key.startswith("cameras/") and key.count("/") >= 2})

    def camera_geometry(self, camera: str, index: int) -> CameraGeometry:
        """Intrinsics ``K`` and pose ``X_WC`` of ``camera`` at frame ``index``."""
        keys = [f"cameras/{camera}/K", f"cameras/{camera}/X_WC"]
        if any(key not in self._specs for key in keys):
            raise KeyError(f"episode {self.path} has no K and X_WC for camera {camera!r}")
        values = self.frame(index, keys)
        return CameraGeometry(K=values[keys[0]], X_WC=values[keys[1]])

    def __repr__(self) -> str:
        return f"EpisodeReader({str(self.path)!r}, frames={self._frame_count})"

    def _zarr(self, key: str) -> zarr.AsyncArray[Any]:
        if key not in self._specs and not key.startswith(PACKED_PREFIX + "/"):
            raise KeyError(f"episode {self.path} has no array {key!r}")
        if key not in self._arrays:
            array = self._group[key]
            if not isinstance(array, zarr.Array) or array.shape[0] < self._frame_count:
                raise EpisodeFormatError(f"episode {self.path}: array {key!r} is missing or shorter than frame_count")
            self._arrays[key] = array.async_array
        return self._arrays[key]
