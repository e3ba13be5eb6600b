"""Writing an episode: ``EpisodeWriter`` appends and commits frames one at a time, ``write_episode`` writes a
whole one. The layout on disk is described in ``sim/episode_format.py``."""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

import numpy as np
import numpy.typing as npt
import zarr
from zarr.core.sync import sync

from sim.atomic_io import fsync_dir
from sim.episode_format import (
    CAPACITY_BLOCK_FRAMES,
    LOCK_NAME,
    PACKED_PREFIX,
    RESERVED_ATTRS,
    SCHEMA_VERSION,
    SMALL_CHUNK_FRAMES,
    ArraySpec,
    AtomicLocalStore,
    fsync_tree,
    pack_layout,
    partial_path_for,
    physical_specs,
    take_writer_lock,
)

FrameValue = npt.ArrayLike  # np.ndarray, scalar or nested sequence
Frame = Mapping[str, FrameValue]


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


def _as_frame_array(key: str, value: Any, spec: ArraySpec | None) -> np.ndarray:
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
        self._specs: dict[str, ArraySpec] = {}
        self._layout: dict[str, tuple[str, int, int]] = {}
        self._physical: dict[str, ArraySpec] = {}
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
            group = zarr.open_group(AtomicLocalStore(partial), mode="a", zarr_format=3, attributes=group_attrs)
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
        specs = {key: ArraySpec(value.shape, value.dtype) for key, value in values.items()}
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
