"""The real station behind Drake's LCM drivers, with the interface teleoperation, recording and rollouts use on the
simulation (`StationSim`): the hand pose and gripper width as measured, setpoints through the same clamps and the
same differential IK, time advanced by the driver's status (one 5 ms cycle each), observations without ground truth.

Every joint command goes through `IiwaArm` (speed-limited steps from what the driver holds, a stale status or an
external torque is a fault) and every width through `WsgGripper` (at most one command per gripper cycle). The
station never moves on its own: `advance` streams the IK solution of the current setpoint, so with no new setpoint
it holds the last one.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pydrake.lcm import DrakeLcm
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator

from sim.commands import clamp_setpoint, ramp_point, robot_observation, setpoint_from_action
from sim.lcm import driver_rules as rules
from sim.lcm.iiwa_arm import ArmFault, IiwaArm
from sim.lcm.lcm_cameras import CameraFault
from sim.lcm.wsg_gripper import WsgGripper
from sim.robot import SimulationOnlyError
from sim.scenario import Scenario
from sim.simulation import CameraFrame, Observation
from sim.station import CameraSpec, build_station, differential_ik
from sim.task_runtime import ObjectConfig

OUT_OF_SIGHT_M = -100.0  # where the drawn station keeps the object, whose pose nobody knows on the real robot

CameraSource = Callable[[], dict[str, CameraFrame]]


def connect(
    scenario: Scenario,
    lcm_url: str,
    suffix: str = "",
    speed_fraction: float = 0.5,
    cameras: Callable[[DrakeLcm], CameraSource] | None = None,
    camera_specs: list[CameraSpec] | None = None,
) -> LcmStation:
    """The station of the drivers on `lcm_url`: a bus, the arm and gripper clients, waiting for each status in real
    time; `cameras` builds the camera source on the same bus (the LCM cameras subscribe to it)."""
    lcm = DrakeLcm(lcm_url)
    source = None if cameras is None else cameras(lcm)
    arm, gripper = IiwaArm(lcm, speed_fraction, suffix), WsgGripper(lcm, suffix)
    return LcmStation(scenario, lcm, arm, gripper, cameras=source, camera_specs=camera_specs)


class LcmStation:
    """The arm and gripper of a real (or simulated-driver) setup, stepped at the controller's rate.

    `next_cycle` waits for the arm's next status (default: take in LCM messages until one arrives); a test passes
    one that steps the simulated drivers. `cameras` gives the newest images of each camera (none: no images), and
    `camera_specs` their intrinsics and calibrated poses; a camera that stops delivering (`CameraFault`) is a fault
    of the station like a stale status, so that no step is commanded or recorded without its images. `station`
    and `context` hold the measured arm and gripper (for drawing the robot as it is; the object is kept out of
    sight).
    """

    simulated = False

    def __init__(
        self,
        scenario: Scenario,
        lcm: DrakeLcm,
        arm: IiwaArm,
        gripper: WsgGripper,
        next_cycle: Callable[[], None] | None = None,
        cameras: CameraSource | None = None,
        camera_specs: list[CameraSpec] | None = None,
    ) -> None:
        # The IK plans joint speeds the arm client will pass, so that the hand keeps to its path when it is slowed.
        fraction = min(scenario.controller.joint_speed_fraction, arm.speed_fraction)
        controller = scenario.controller.model_copy(update={"joint_speed_fraction": fraction})
        self.scenario = scenario.model_copy(update={"render": False, "controller": controller})
        self.lcm, self.arm, self.gripper = lcm, arm, gripper
        self._next_cycle = next_cycle or self.arm.wait_for_next_status
        self._cameras = cameras
        self.cameras = list(camera_specs or [])
        self.station = build_station(self.scenario)  # the arm model and hand frame E the simulation controls with
        self.context = self.station.diagram.CreateDefaultContext()
        self._drawn = self.station.plant.GetMyMutableContextFromRoot(self.context)
        self.station.plant.SetFreeBodyPose(
            self._drawn, self.station.object_body, RigidTransform(np.array([0.0, 0.0, OUT_OF_SIGHT_M]))
        )
        self._plant, self._frame = self.station.controller_plant, self.station.ee_frame
        self._plant_context = self._plant.CreateDefaultContext()
        self._ik = differential_ik(self.scenario, self._plant, self._frame)
        self._ik_sim = Simulator(self._ik)
        self._ik_context = self._ik_sim.get_mutable_context()
        self._ik_input = self._ik.GetInputPort("X_AE_desired")
        self.control_dt = 1.0 / self.scenario.controller.control_rate_hz
        self.ik_dt = 1.0 / self.scenario.controller.ik_rate_hz
        self.X_WE_cmd = RigidTransform()
        self.width_cmd = self.scenario.initial_gripper_width_m
        self._ramp_from, self._ramp_t0 = RigidTransform(), 0.0
        self._R_WE_start = RotationMatrix()
        self._t0 = 0.0
        self._q_target: np.ndarray | None = None
        self._camera_fault: str | None = None

    # -- state -----------------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Seconds since `start`, on the arm client's clock."""
        return self.arm.clock() - self._t0

    def hand_pose(self) -> RigidTransform:
        """X_WE of the measured joints (the controller model's hand frame)."""
        self._plant.SetPositions(self._plant_context, self.arm.measured)
        return self._frame.CalcPoseInWorld(self._plant_context)

    def gripper_width(self) -> float:
        return self.gripper.width_m

    def reset(self, config: ObjectConfig) -> Observation:
        """`start`: the app never places the object or moves the arm home on a real robot (`config` is where the
        operator put the object, for the record)."""
        return self.start()

    @property
    def fault(self) -> str | None:
        """Why the arm or the gripper is not being commanded (until `rearm`), or None."""
        return self.arm.fault or self.gripper.fault or self._camera_fault

    def rearm(self) -> None:
        """Clear the faults once both statuses are fresh again; the setpoint and the IK start from where the robot
        is now. ArmFault when it cannot be re-armed yet."""
        self.lcm.HandleSubscriptions(0)  # what came while faulted (nothing took in messages)
        if self._cameras is not None:
            try:
                self._cameras()
            except CameraFault as exc:
                raise ArmFault(str(exc)) from None
        self.arm.rearm()
        self.gripper.rearm()
        self._camera_fault = None
        q = self.arm.measured
        self._ik.SetPositions(self._ik_context, q)
        self._q_target = q
        X_WE = self.hand_pose()
        self.X_WE_cmd, self._ramp_from, self._ramp_t0 = X_WE, X_WE, self.time_s
        self.width_cmd = self.gripper.width_m

    def set_object_wrench(self, wrench_W: np.ndarray) -> None:
        if np.any(np.asarray(wrench_W) != 0.0):
            raise SimulationOnlyError("pushes exist only in the simulation: push the real object by hand")

    def start(self) -> Observation:
        """Take the robot as it is: wait for both drivers, hold the measured hand pose and width; time starts at 0.
        The real robot is never reset by the app: putting the object (and the arm) where an episode starts is the
        operator's."""
        for _ in range(round(rules.STATUS_TIMEOUT_S / rules.STATUS_PERIOD_S)):
            if self.arm.status is not None and self.gripper.status is not None:
                break
            self._next_cycle()
        else:
            missing = self.arm.status_channel if self.arm.status is None else self.gripper.status_channel
            raise TimeoutError(f"no status on {missing} in {rules.STATUS_TIMEOUT_S:g} s: are the drivers running?")
        self._t0 = self.arm.clock()
        q = self.arm.measured
        self._ik.SetPositions(self._ik_context, q)
        self._ik_context.SetTime(0.0)
        self._ik_sim.Initialize()
        self._q_target = q
        X_WE = self.hand_pose()
        self.X_WE_cmd, self._ramp_from, self._ramp_t0 = X_WE, X_WE, 0.0
        self.width_cmd = self.gripper.width_m
        self._R_WE_start = X_WE.rotation()
        return self.observe(render=False)

    # -- commands --------------------------------------------------------------------------------------------
    def command_setpoint(self, X_WE_cmd: RigidTransform, width_m: float) -> bool:
        """Set the hand setpoint and width through the simulation's clamps; returns whether a clamp changed them."""
        clamped = clamp_setpoint(self.hand_pose(), X_WE_cmd, width_m, self.scenario.controller)
        now = self.time_s
        self._ramp_from, self._ramp_t0 = self._reference_at(now), now
        self.X_WE_cmd, self.width_cmd = clamped.X_WE_cmd, clamped.width_m
        self.gripper.command(self.width_cmd)
        return clamped.clamped

    def apply_action(self, action: np.ndarray) -> bool:
        X_WE_cmd, width = setpoint_from_action(self.hand_pose(), action)
        return self.command_setpoint(X_WE_cmd, width)

    def _reference_at(self, time_s: float) -> RigidTransform:
        s = (time_s - self._ramp_t0) / self.control_dt
        if not self.scenario.ramps_setpoints or s >= 1.0:
            return self.X_WE_cmd
        return ramp_point(self._ramp_from, self.X_WE_cmd, max(s, 0.0))

    def advance(self, duration_s: float | None = None) -> None:
        """Stream the setpoint's joint positions to the arm for `duration_s` (default: one control period), one
        command per driver status; the IK integrates at its own rate as in the simulation."""
        if self._q_target is None:
            raise RuntimeError("start() the station first")
        if self._camera_fault is not None:
            raise ArmFault(self._camera_fault)
        cycles = max(1, round((self.control_dt if duration_s is None else duration_s) / rules.STATUS_PERIOD_S))
        for _ in range(cycles):
            self._next_cycle()
            now = self.time_s
            if now >= self._ik_context.get_time() + self.ik_dt - 1e-9:
                self._ik_input.FixValue(self._ik_context, self._reference_at(now + self.ik_dt))
                self._ik_sim.AdvanceTo(now)
                self._q_target = np.asarray(self._ik.get_output_port().Eval(self._ik_context), float)
            self.arm.command(self._q_target)
            self.gripper.poll()

    def step(self, action: np.ndarray, render: bool = True) -> Observation:
        self.apply_action(action)
        self.advance()
        return self.observe(render=render)

    # -- observation -----------------------------------------------------------------------------------------
    def observe(self, render: bool = True) -> Observation:
        """What the robot measures now, and the cameras' newest images when `render` (none while a camera is at
        fault); no ground truth."""
        X_WE = self.hand_pose()
        width = self.gripper.width_m
        q = self.arm.measured
        plant = self.station.plant
        plant.SetPositions(self._drawn, self.station.iiwa, q)
        plant.SetPositions(self._drawn, self.station.wsg, np.array([width / 2.0, width / 2.0]))
        self.context.SetTime(self.time_s)
        return Observation(
            time_s=self.time_s,
            q=q,
            gripper_width_m=width,
            X_WE=X_WE,
            o_robot=robot_observation(X_WE, self._R_WE_start, width),
            X_WO=None,
            cameras=self._camera_frames() if render and self._cameras is not None else {},
        )

    def _camera_frames(self) -> dict[str, CameraFrame]:
        assert self._cameras is not None
        self.lcm.HandleSubscriptions(0)  # the newest images, also where nothing advanced the station
        try:
            return self._cameras()
        except CameraFault as exc:
            self._camera_fault = str(exc)
            return {}

    def close(self) -> None:
        """Nothing to release: the drivers hold the last command (the arm's hold is the driver's own)."""
