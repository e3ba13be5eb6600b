"""Which station the settings mean (`VMC_ROBOT`, `VMC_CAMERAS`): the Drake simulation, or the real arm and gripper
over LCM with the cameras `VMC_CAMERAS` names at the poses of the calibration file. Teleop, recording and the
robot's evaluations build their station here."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING

from server.settings import Settings
from sim.robot import Robot
from sim.scenario import Scenario

if TYPE_CHECKING:
    from pydrake.lcm import DrakeLcm

    from sim.calibration.calibration_file import CalibrationFile
    from sim.lcm.station import CameraSource, LcmStation
    from sim.station import CameraSpec


class CameraSetupError(RuntimeError):
    """The real cameras cannot be used as set up (no calibration file, a camera it lacks)."""


def robot_factory(settings: Settings) -> Callable[[Scenario], Robot]:
    """What drives a scenario as the settings say: the simulation, or the real station over LCM."""
    from sim.simulation import StationSim

    if settings.robot == "sim":
        return StationSim
    return lambda scenario: open_lcm_station(settings, scenario)


def open_lcm_station(settings: Settings, scenario: Scenario) -> LcmStation:
    """The real station on the settings' LCM bus with its cameras (waits for nothing: `start` waits for the
    drivers)."""
    from sim.lcm.station import connect

    cameras, specs = real_cameras(settings)
    return connect(
        scenario,
        settings.lcm_url,
        settings.lcm_channel_suffix,
        settings.iiwa_speed_fraction,
        cameras=cameras,
        camera_specs=specs,
    )


def real_cameras(settings: Settings) -> tuple[Callable[[DrakeLcm], CameraSource] | None, list[CameraSpec]]:
    """How to build the camera source on the station's bus, and the cameras' specs; none with VMC_CAMERAS=none."""
    kind = settings.resolved_cameras
    if kind == "none":
        return None, []
    from sim.calibration.camera_rig import camera_specs, undistorters

    calibration = _calibration(settings)
    names = list(calibration.cameras)
    specs, undistort = camera_specs(calibration, names), undistorters(calibration, names)
    if kind == "lcm":
        from sim.lcm.lcm_cameras import LcmCameras

        return (lambda lcm: LcmCameras(lcm, names, undistort)), specs
    from sim.realsense import RealSenseCameras

    sizes = {(s.width, s.height) for s in specs}
    if len(sizes) != 1:
        raise CameraSetupError(f"the RealSense cameras stream at one size; the calibration file has {sorted(sizes)}")
    ((width, height),) = sizes
    realsense = RealSenseCameras(names, width, height, undistort=undistort)
    specs = [replace(spec, K=realsense.intrinsics[spec.name]) for spec in specs]  # K from the device, X_WC calibrated
    return (lambda _lcm: realsense), specs


def _calibration(settings: Settings) -> CalibrationFile:
    from sim.calibration.calibration_file import load_calibration

    path = settings.resolved_calibration_file
    if not path.exists():
        raise CameraSetupError(
            f"VMC_CAMERAS={settings.resolved_cameras} needs the cameras' calibration, and {path} does not exist: "
            "run `vmc calibrate cameras` (or set VMC_CALIBRATION_FILE), or set VMC_CAMERAS=none"
        )
    return load_calibration(path)
