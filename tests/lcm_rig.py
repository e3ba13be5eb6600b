"""Simulated arm, gripper and RGB-D camera drivers on one in-process LCM bus (`memq://`), stepped together, and the
calibration file of their cameras: the real station's tests (teleop, recording, cameras, calibration, evaluation on
the robot) drive `LcmStation` against them."""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime

import numpy as np
from pydrake.lcm import DrakeLcm

from sim.calibration.calibration_file import CalibrationFile, CameraCalibration, Residuals, ViewCounts
from sim.calibration.camera_rig import camera_specs as rig_specs
from sim.lcm import driver_rules as rules
from sim.lcm.iiwa_arm import IiwaArm
from sim.lcm.lcm_cameras import LcmCameras
from sim.lcm.sim_cameras import SimulatedRgbdCameras
from sim.lcm.sim_driver import SimulatedIiwaDriver
from sim.lcm.sim_wsg import SimulatedWsgDriver
from sim.lcm.station import CameraSource, LcmStation
from sim.lcm.wsg_gripper import WsgGripper
from sim.scenario import Scenario
from sim.station import CameraSpec, camera_spec
from sim.task_runtime import ObjectConfig

PER_GRIPPER_CYCLE = round(rules.WSG_PERIOD_S / rules.STATUS_PERIOD_S)
PER_CAMERA_FRAME = 20  # 10 Hz
COMMAND_CHANNELS = (rules.COMMAND_CHANNEL, rules.WSG_COMMAND_CHANNEL)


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
    """Simulated arm, gripper and (with `cameras`) RGB-D camera drivers on one in-process bus, stepped together
    (the gripper at its 20 Hz, the cameras at 10 Hz). The drivers start at `scenario`'s start pose, or, without one,
    at the first station's (as `make_robot` is handed a scenario). `later(cycles, f)` runs `f` that many driver
    cycles from now (a stall, a Ctrl-C); `commands` counts the commands sent to the drivers, `opened` the stations
    built on them."""

    def __init__(self, scenario: Scenario | None = None, *, cameras: bool = True) -> None:
        self.lcm = DrakeLcm("memq://")
        self.scenario = scenario
        self.arm_driver: SimulatedIiwaDriver | None = None
        self.wsg_driver: SimulatedWsgDriver | None = None
        self.camera_driver: SimulatedRgbdCameras | None = None
        self.cameras_on = cameras
        self.cycle = self.commands = self.opened = 0
        self._later: dict[int, list[Callable[[], None]]] = {}
        for channel in COMMAND_CHANNELS:
            self.lcm.Subscribe(channel, self._count)
        if scenario is not None:
            self._start_drivers(scenario)

    def _start_drivers(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.arm_driver = SimulatedIiwaDriver(self.lcm, np.deg2rad(scenario.q0_deg))
        self.wsg_driver = SimulatedWsgDriver(self.lcm, width_mm=1000 * scenario.initial_gripper_width_m)
        if self.cameras_on:
            self.camera_driver = SimulatedRgbdCameras(self.lcm, scenario, ObjectConfig(0.0, 0.0, 0.0))

    def _count(self, data: bytes) -> None:
        self.commands += 1

    def clock(self) -> float:
        return self.arm_driver.time_s if self.arm_driver is not None else 0.0

    def later(self, cycles: int, f: Callable[[], None]) -> None:
        self._later.setdefault(self.cycle + cycles, []).append(f)

    def next_cycle(self) -> None:
        assert self.arm_driver is not None and self.wsg_driver is not None, "no station opened on the rig yet"
        self.arm_driver.step()
        self.cycle += 1
        if self.cycle % PER_GRIPPER_CYCLE == 0:
            self.wsg_driver.step()
        self.lcm.HandleSubscriptions(0)
        if self.camera_driver is not None and self.cameras_on and self.cycle % PER_CAMERA_FRAME == 0:
            self.camera_driver.step()
            self.lcm.HandleSubscriptions(0)
        for f in self._later.pop(self.cycle, []):
            f()

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / rules.STATUS_PERIOD_S)):
            self.next_cycle()

    def station(
        self,
        scenario: Scenario | None = None,
        cameras: CameraSource | None = None,
        camera_specs: list[CameraSpec] | None = None,
    ) -> LcmStation:
        """The real station on the drivers, past their first-command guard. Its cameras: `cameras` and
        `camera_specs` when given, else the simulated cameras' images as `LcmCameras` reads them with the specs a
        calibration file would give, else none."""
        scenario = scenario or self.scenario
        assert scenario is not None, "the rig's drivers start with a scenario"
        if self.arm_driver is None:
            self._start_drivers(scenario)
        self.opened += 1
        if cameras is None and self.camera_driver is not None:
            calibration = calibration_of(scenario)
            names = list(calibration.cameras)
            cameras, camera_specs = LcmCameras(self.lcm, names, clock=self.clock), rig_specs(calibration, names)
        arm, gripper = IiwaArm(self.lcm, clock=self.clock), WsgGripper(self.lcm, clock=self.clock)
        self.run(0.4)  # the drivers' first statuses, past the start guard
        return LcmStation(scenario, self.lcm, arm, gripper, self.next_cycle, cameras=cameras, camera_specs=camera_specs)
