"""Where a calibration rig's images come from, and which of them are fresh: sent after the arm had settled.

A view must show the hand where it was measured, so the rig marks the moment the arm has settled (`settled`) and
takes, for each camera, the first image sent after it (`fresh`), never one buffered from before a move.
- `LcmImageFeed`: realsense2-lcm-driver's `lcmt_image_array` channels; images counted as they arrive;
- `RealSenseImageFeed`: cameras read through `pyrealsense2`; a frame set is fresh when its timestamp (the SDK's
  global time, the host's clock in milliseconds) is after the moment marked.
Images are the cameras' raw ones (distorted): the calibration models the lens itself.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from typing import Protocol

import numpy as np
from pydrake.lcm import DrakeLcm

from sim.lcm.image_messages import camera_channel
from sim.simulation import CameraFrame


class ImageFeed(Protocol):
    """The rig's cameras' images, and which are fresh."""

    def settled(self) -> None:
        """Mark now: images wanted from here on are those sent after it."""

    def fresh(self, name: str) -> np.ndarray | None:
        """The RGB image (H, W, 3) of camera `name` sent since the last `settled`, or None when none has come yet
        (without waiting)."""

    def source(self, name: str) -> str:
        """Where `name`'s images come from, for a message that it sent none."""


class LcmImageFeed:
    """The cameras `names` on `lcm`, their newest images from `images` (`LcmCameras` without undistortion)."""

    def __init__(self, lcm: DrakeLcm, images: Callable[[], Mapping[str, CameraFrame]], names: Sequence[str]) -> None:
        self._images = images
        self._arrived = dict.fromkeys(names, 0)
        self._settled_at = dict(self._arrived)
        for name in names:
            lcm.Subscribe(camera_channel(name), partial(self._count, name))

    def _count(self, name: str, _data: bytes) -> None:
        self._arrived[name] += 1

    def settled(self) -> None:
        self._settled_at = dict(self._arrived)

    def fresh(self, name: str) -> np.ndarray | None:
        if self._arrived[name] <= self._settled_at[name]:
            return None
        return self._images()[name].rgb

    def source(self, name: str) -> str:
        return f"channel {camera_channel(name)}"


class PolledCameras(Protocol):
    def poll(self, serial: str) -> tuple[CameraFrame, float] | None: ...


class RealSenseImageFeed:
    """Cameras read through pyrealsense2 (`sim.realsense.RealSenseCameras`, raw: no undistortion), by serial."""

    def __init__(self, cameras: Mapping[str, PolledCameras], clock: Callable[[], float] = time.time) -> None:
        self._cameras = dict(cameras)
        self._clock = clock
        self._since = clock()

    def settled(self) -> None:
        self._since = self._clock()

    def fresh(self, name: str) -> np.ndarray | None:
        polled = self._cameras[name].poll(name)
        if polled is None:
            return None
        frame, sent_s = polled
        return frame.rgb if sent_s > self._since else None

    def source(self, name: str) -> str:
        return f"RealSense {name}"
