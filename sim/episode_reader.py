"""Reading an episode, finalized or still being written: ``EpisodeReader`` sees its committed frames. The layout
on disk is described in ``sim/episode_format.py``."""

from __future__ import annotations

import asyncio
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.core.sync import sync

from sim.episode_format import PACKED_PREFIX, EpisodeFormatError, open_group


@dataclass(frozen=True)
class CameraGeometry:
    """Intrinsics and pose of one camera at one frame."""

    K: np.ndarray  # (3, 3)
    X_WC: np.ndarray  # (4, 4) pose of camera C in world W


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

    def camera_names(self, images: bool = True) -> list[str]:
        """Names of the cameras whose images were recorded; with `images=False`, also of those whose geometry alone
        was (a simulation run without rendering records each camera's K and X_WC and the projected ground truth)."""
        cameras = {key.split("/")[1] for key in self._specs if key.startswith("cameras/") and key.count("/") >= 2}
        return sorted(c for c in cameras if not images or f"cameras/{c}/rgb" in self._specs)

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
