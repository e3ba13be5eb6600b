"""A real rig's cameras as the station uses them: each camera's `CameraSpec` (K and X_WC from the calibration file)
and the undistortion that turns its images into the pinhole images the store, the descriptors and the keypoints'
3D lifting assume."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from sim.calibration.calibration_file import CalibrationFile, CameraCalibration
from sim.simulation import CameraFrame
from sim.station import CameraSpec


class CameraFrameError(ValueError):
    """A camera's image is not what its calibration describes (another size)."""


def camera_specs(calibration: CalibrationFile, names: Sequence[str] | None = None) -> list[CameraSpec]:
    """The specs of `names` (default: every camera in the file, in its order); a name it lacks is a KeyError naming
    the cameras it has."""
    chosen = list(calibration.cameras) if names is None else list(names)
    missing = [n for n in chosen if n not in calibration.cameras]
    if missing:
        raise KeyError(f"no calibration for camera(s) {missing}; the file has {sorted(calibration.cameras)}")
    return [spec_of(name, calibration.cameras[name]) for name in chosen]


def spec_of(name: str, camera: CameraCalibration) -> CameraSpec:
    return CameraSpec(name, camera.K_matrix(), camera.X_WC_matrix(), camera.width, camera.height)


class Undistorter:
    """Remaps a camera's images to its pinhole model (same K); colour bilinear, depth nearest (a depth is never
    blended across an edge). A camera calibrated without distortion passes its images through unchanged."""

    def __init__(self, name: str, camera: CameraCalibration) -> None:
        self.name, self.size = name, (camera.width, camera.height)
        dist = camera.distortion_vector()
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        if np.any(dist != 0.0):
            K = camera.K_matrix()
            self._maps = cv2.initUndistortRectifyMap(K, dist, None, K, self.size, cv2.CV_32FC1)

    def __call__(self, frame: CameraFrame) -> CameraFrame:
        height, width = frame.rgb.shape[:2]
        if (width, height) != self.size:
            raise CameraFrameError(
                f"camera {self.name} sends {width}x{height} images; its calibration is for {self.size[0]}x"
                f"{self.size[1]}: set the camera's resolution or calibrate it again"
            )
        if self._maps is None:
            return frame
        mx, my = self._maps
        rgb = cv2.remap(frame.rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        depth = cv2.remap(frame.depth_mm, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        return CameraFrame(rgb=rgb, depth_mm=depth, label=frame.label)


def undistorters(calibration: CalibrationFile, names: Sequence[str]) -> dict[str, Undistorter]:
    return {name: Undistorter(name, calibration.cameras[name]) for name in names}
