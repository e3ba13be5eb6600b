"""The newest RGB-D frame of each camera on the LCM bus, as realsense2-lcm-driver publishes them (one channel per
camera serial, `sim/lcm/image_messages.py`), undistorted to the calibrated pinhole model.

A camera that has sent nothing for `max_age_s`, or whose images cannot be used, is a `CameraFault`: the station
stops commanding until it is re-armed, so that no step is recorded without its images.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from functools import partial

from pydrake.lcm import DrakeLcm

from sim.calibration.camera_rig import CameraFrameError, Undistorter
from sim.lcm.image_messages import ImageMessageError, camera_channel, decode_rgbd
from sim.simulation import CameraFrame

MAX_AGE_S = 0.5  # the driver publishes at 30 Hz; a camera silent this long has stopped


class CameraFault(RuntimeError):
    """A camera is not delivering usable images: which one and why."""


class LcmCameras:
    """Subscribes to each named camera's channel; calling it gives every camera's newest frame (decoded once)."""

    def __init__(
        self,
        lcm: DrakeLcm,
        names: Sequence[str],
        undistort: Mapping[str, Undistorter] | None = None,
        max_age_s: float = MAX_AGE_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.names = list(names)
        self.max_age_s, self._clock = max_age_s, clock
        self._undistort = dict(undistort or {})
        self._newest: dict[str, tuple[float, bytes]] = {}
        self._decoded: dict[str, tuple[bytes, CameraFrame]] = {}
        self.channels = {name: camera_channel(name) for name in self.names}
        for name, channel in self.channels.items():
            lcm.Subscribe(channel, partial(self._take, name))

    def _take(self, name: str, data: bytes) -> None:
        self._newest[name] = (self._clock(), data)

    def stale(self) -> str | None:
        """Why a camera's images cannot be used now (none yet, too old), or None."""
        now = self._clock()
        for name in self.names:
            if name not in self._newest:
                return f"no image from camera {name} yet (channel {self.channels[name]}): is its driver running?"
            age = now - self._newest[name][0]
            if age > self.max_age_s:
                return f"camera {name} sent no image for {1000 * age:.0f} ms (channel {self.channels[name]})"
        return None

    def __call__(self) -> dict[str, CameraFrame]:
        why = self.stale()
        if why is not None:
            raise CameraFault(why)
        return {name: self._frame(name) for name in self.names}

    def _frame(self, name: str) -> CameraFrame:
        data = self._newest[name][1]
        cached = self._decoded.get(name)
        if cached is not None and cached[0] is data:
            return cached[1]
        try:
            frame = decode_rgbd(data).frame
            if name in self._undistort:
                frame = self._undistort[name](frame)
        except (ImageMessageError, CameraFrameError) as exc:
            raise CameraFault(f"camera {name}: {exc}") from exc
        self._decoded[name] = (data, frame)
        return frame
