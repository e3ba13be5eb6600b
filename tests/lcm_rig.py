"""Simulated arm, gripper and RGB-D camera drivers on one in-process LCM bus (`memq://`), stepped together, and the
calibration file of their cameras: the real station's tests drive `LcmStation` against them."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
from pydrake.lcm import DrakeLcm

from sim.calibration.calibration_file import CalibrationFile, CameraCalibration, Residuals, ViewCounts
from sim.calibration.camera_rig import camera_specs
from sim.lcm import driver_rules as rules
from sim.lcm.iiwa_arm import IiwaArm
from sim.lcm.lcm_cameras import LcmCameras
from sim.lcm.sim_cameras import SimulatedRgbdCameras
from sim.lcm.sim_driver import SimulatedIiwaDriver
from sim.lcm.sim_wsg import SimulatedWsgDriver
from sim.lcm.station import LcmStation
from sim.lcm.wsg_gripper import WsgGripper
from sim.scenario import Scenario
from sim.station import camera_spec
from sim.task_runtime import ObjectConfig

PER_GRIPPER_CYCLE = round(rules.WSG_PERIOD_S / rules.STATUS_PERIOD_S)
PER_CAMERA_FRAME = 20  # 10 Hz


def calibration_of(scenario: Scenario, distortion: list[float] | None = None) -> CalibrationFile:
    """The true intrinsics and poses of the scenario's cameras, as a calibration would find them."""
    cameras = {}
    for cam in scenario.cameras:
        spec = camera_spec(cam)
        cameras[cam.name] = CameraCalibration(
            width=spec.width,
            height=spec.height,
            K=spec.K.tolist(),
            distortion=distortion or [0.0] * 5,
            X_WC=spec.X_WC.tolist(),
            date=datetime(2026, 12, 23, tzinfo=UTC),
            views=ViewCounts(train=9, heldout=3),
            residuals=Residuals(train_px=0.1),
        )
    return CalibrationFile(cameras=cameras)


class Rig:
    """Simulated arm, gripper and camera drivers on one in-process bus, stepped together (cameras at 10 Hz)."""

    def __init__(self, scenario: Scenario) -> None:
        self.lcm = DrakeLcm("memq://")
        self.scenario = scenario
        self.arm_driver = SimulatedIiwaDriver(self.lcm, np.deg2rad(scenario.q0_deg))
        self.wsg_driver = SimulatedWsgDriver(self.lcm, width_mm=1000 * scenario.initial_gripper_width_m)
        self.camera_driver = SimulatedRgbdCameras(self.lcm, scenario, ObjectConfig(0.0, 0.0, 0.0))
        self.cameras_on = True
        self.cycle = 0

    def clock(self) -> float:
        return self.arm_driver.time_s

    def next_cycle(self) -> None:
        self.arm_driver.step()
        self.cycle += 1
        if self.cycle % PER_GRIPPER_CYCLE == 0:
            self.wsg_driver.step()
        self.lcm.HandleSubscriptions(0)
        if self.cameras_on and self.cycle % PER_CAMERA_FRAME == 0:
            self.camera_driver.step()
            self.lcm.HandleSubscriptions(0)

    def station(self) -> LcmStation:
        calibration = calibration_of(self.scenario)
        names = list(calibration.cameras)
        cameras = LcmCameras(self.lcm, names, clock=self.clock)
        arm, gripper = IiwaArm(self.lcm, clock=self.clock), WsgGripper(self.lcm, clock=self.clock)
        for _ in range(round(0.4 / rules.STATUS_PERIOD_S)):
            self.next_cycle()
        specs = camera_specs(calibration, names)
        return LcmStation(self.scenario, self.lcm, arm, gripper, self.next_cycle, cameras=cameras, camera_specs=specs)
