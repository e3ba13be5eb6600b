"""RealSense cameras on this machine through `pyrealsense2` (the `realsense` extra): colour and depth aligned to
colour, depth in millimetres as the store keeps it, the colour stream's intrinsics from the device.

Each call gives every camera's newest frame set (it waits up to `timeout_ms` for a camera that has none yet); a camera
that delivers nothing in that time is a `CameraFault`, as a silent camera on the LCM bus is.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from sim.calibration.camera_rig import CameraFrameError, Undistorter
from sim.lcm.lcm_cameras import CameraFault
from sim.simulation import CameraFrame

WAIT_MS = 500


class RealSenseMissingError(RuntimeError):
    """pyrealsense2 is not installed."""


def import_realsense() -> Any:
    try:
        return importlib.import_module("pyrealsense2")
    except ImportError as exc:
        raise RealSenseMissingError(
            "VMC_CAMERAS=realsense needs pyrealsense2: pip install 'visuomotor-correspondence[realsense]'"
        ) from exc


def K_of(intrinsics: Any) -> np.ndarray:
    """The pinhole matrix of a pyrealsense2 `intrinsics`.  # (3, 3)"""
    return np.array([[intrinsics.fx, 0.0, intrinsics.ppx], [0.0, intrinsics.fy, intrinsics.ppy], [0.0, 0.0, 1.0]])


def depth_mm(depth_units: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """The device's depth units as millimetres (uint16, 0 = no reading)."""
    mm = np.rint(np.asarray(depth_units, np.float64) * (depth_scale_m * 1000.0))
    return np.clip(mm, 0, np.iinfo(np.uint16).max).astype(np.uint16)


class RealSenseCameras:
    """Streams colour (RGB8) and depth (Z16) at `width` x `height` and `fps` from each serial, depth aligned to
    colour by the SDK."""

    def __init__(
        self,
        serials: Sequence[str],
        width: int,
        height: int,
        fps: int = 30,
        undistort: Mapping[str, Undistorter] | None = None,
        rs: Any = None,
    ) -> None:
        self._rs = rs if rs is not None else import_realsense()
        self.names = list(serials)
        self._undistort = dict(undistort or {})
        self._pipes: dict[str, tuple[Any, Any, float]] = {}
        self.intrinsics: dict[str, np.ndarray] = {}
        try:
            for serial in self.names:
                self._start(serial, width, height, fps)
        except BaseException:
            self.close()
            raise

    def _start(self, serial: str, width: int, height: int, fps: int) -> None:
        rs = self._rs
        pipeline, config = rs.pipeline(), rs.config()
        config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise CameraFault(f"RealSense {serial}: cannot stream {width}x{height} at {fps} fps ({exc})") from exc
        scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        color = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.intrinsics[serial] = K_of(color)
        self._pipes[serial] = (pipeline, rs.align(rs.stream.color), scale)

    def __call__(self) -> dict[str, CameraFrame]:
        return {serial: self._frame(serial) for serial in self.names}

    def poll(self, serial: str) -> tuple[CameraFrame, float] | None:
        """The frame set `serial` has ready, with the time it was taken (seconds of the host's clock: the SDK's
        global time), or None when none is ready (without waiting)."""
        frames = self._pipes[serial][0].poll_for_frames()
        if not frames:
            return None
        domain = frames.get_frame_timestamp_domain()
        if domain not in (self._rs.timestamp_domain.global_time, self._rs.timestamp_domain.system_time):
            raise CameraFault(
                f"RealSense {serial}: its frame times are the device's ({domain}), not the host's: turn the "
                "camera's global time on (RS2_OPTION_GLOBAL_TIME_ENABLED)"
            )
        return self._converted(serial, frames), float(frames.get_timestamp()) / 1000.0

    def _frame(self, serial: str) -> CameraFrame:
        pipeline = self._pipes[serial][0]
        try:
            frames = pipeline.wait_for_frames(WAIT_MS)
        except RuntimeError as exc:
            raise CameraFault(f"RealSense {serial}: no frames in {WAIT_MS} ms ({exc})") from exc
        return self._converted(serial, frames)

    def _converted(self, serial: str, frames: Any) -> CameraFrame:
        _, align, scale = self._pipes[serial]
        aligned = align.process(frames)
        color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
        if not color or not depth:
            raise CameraFault(f"RealSense {serial}: a frame set without colour or depth")
        frame = CameraFrame(
            rgb=np.array(np.asanyarray(color.get_data()), np.uint8),
            depth_mm=depth_mm(np.asanyarray(depth.get_data()), scale),
            label=None,
        )
        try:
            return self._undistort[serial](frame) if serial in self._undistort else frame
        except CameraFrameError as exc:
            raise CameraFault(str(exc)) from exc

    def close(self) -> None:
        for pipeline, _, _ in self._pipes.values():
            with contextlib.suppress(RuntimeError):  # a pipeline that never started
                pipeline.stop()
        self._pipes.clear()
