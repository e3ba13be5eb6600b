"""A running station: reset to an object configuration, apply actions at the control rate, observe.

This is the loop that teleoperation, the scripted experts, recording and policy rollouts all share.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.math import SpatialVelocity
from pydrake.systems.analysis import Simulator

from sim.commands import clamp_setpoint, ramp_point, robot_observation, setpoint_from_action
from sim.render_pool import RenderPool
from sim.scenario import Scenario
from sim.station import CameraSpec, Station, build_station, camera_spec
from sim.task_runtime import ObjectConfig


class NoGroundTruthError(ValueError):
    """Something that needs the object's true pose ran where it is not known (the real robot)."""


@dataclass
class CameraFrame:
    """One camera's images at one step."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16, 0 = no reading
    label: np.ndarray | None  # (H, W) int16 body-index labels; None when the scenario renders none


@dataclass
class Observation:
    """Everything known at one control step (ground truth included in a simulation; recorders keep it apart)."""

    time_s: float
    q: np.ndarray  # (7,) arm joint positions
    gripper_width_m: float
    X_WE: RigidTransform
    o_robot: np.ndarray  # (13,)
    X_WO: RigidTransform | None  # the object's true pose; None on the real robot, where nobody knows it
    cameras: dict[str, CameraFrame] = field(default_factory=dict)

    def object_pose(self) -> RigidTransform:
        """The object's true pose, which only a simulation knows (the experts and ground-truth methods need it)."""
        if self.X_WO is None:
            raise NoGroundTruthError(
                "the object's true pose is not known on the real robot: scripted experts, gt_2d and gt_3d run in the "
                "simulation only"
            )
        return self.X_WO


class StationSim:
    """Owns a station diagram, its simulator and context (a `sim.robot.Robot`, as the real station over LCM is)."""

    simulated = True
    fault: str | None = None  # a simulation never faults

    def rearm(self) -> None:
        """Nothing to re-arm in a simulation."""

    def __init__(self, scenario: Scenario, parallel_render: bool = False) -> None:
        """With `parallel_render`, cameras render in one process each (sim/render_pool.py), beside physics."""
        self.scenario = scenario
        self._pool: RenderPool | None = None
        rendering = scenario.render and bool(scenario.cameras)
        if parallel_render and rendering:
            self.station: Station = build_station(scenario.model_copy(update={"render": False}))
            self._pool = RenderPool(scenario)
        else:
            self.station = build_station(scenario)
        self.cameras: list[CameraSpec] = [camera_spec(c) for c in scenario.cameras] if rendering else []
        self._rendered: deque[dict[str, CameraFrame]] = deque()  # in-process renders not yet collected
        self.simulator = Simulator(self.station.diagram)
        self.context = self.simulator.get_mutable_context()
        self._default_context = self.station.diagram.CreateDefaultContext()
        self.control_dt = 1.0 / scenario.controller.control_rate_hz
        d = self.station.diagram
        self._plant_context = self.station.plant.GetMyMutableContextFromRoot(self.context)
        self._X_cmd_port = d.GetInputPort("X_WE_cmd")
        self._width_port = d.GetInputPort("gripper_width_cmd")
        self._wrench_port = d.GetInputPort("object_wrench_W")
        self.ik_dt = 1.0 / scenario.controller.ik_rate_hz
        self.X_WE_cmd = RigidTransform()
        self.width_cmd = scenario.initial_gripper_width_m
        # The setpoint ramp: from `_ramp_from` at `_ramp_t0` to `X_WE_cmd` one control period later.
        self._ramp_from = RigidTransform()
        self._ramp_t0 = 0.0
        self._R_WE_start = RotationMatrix()
        self.object_config = ObjectConfig(0.0, 0.0, 0.0)

    # -- state -----------------------------------------------------------------------------------------------
    def object_pose_for(self, config: ObjectConfig) -> RigidTransform:
        """World pose of the object at `config`, resting on the table."""
        nx, ny, _ = self.scenario.object_nominal_W
        return RigidTransform(
            RollPitchYaw(0.0, 0.0, np.deg2rad(config.yaw_deg)), [nx + config.x, ny + config.y, self._rest_height()]
        )

    def _rest_height(self) -> float:
        from sim.objects import object_rest_height_m

        return float(object_rest_height_m(self.scenario.task.object))

    def reset(self, config: ObjectConfig) -> Observation:
        """Put the arm home, the gripper at its initial width, the object at `config`; time starts at 0."""
        plant, st = self.station.plant, self.station
        self.context.SetTimeStateAndParametersFrom(self._default_context)
        plant.SetPositions(self._plant_context, st.iiwa, st.q0())
        plant.SetVelocities(self._plant_context, st.iiwa, np.zeros(7))
        half = self.scenario.initial_gripper_width_m / 2.0
        plant.SetPositions(self._plant_context, st.wsg, np.array([half, half]))
        plant.SetVelocities(self._plant_context, st.wsg, np.zeros(2))
        plant.SetFreeBodyPose(self._plant_context, st.object_body, self.object_pose_for(config))
        plant.SetFreeBodySpatialVelocity(self._plant_context, st.object_body, SpatialVelocity(np.zeros(3), np.zeros(3)))
        st.ik.SetPositions(st.ik.GetMyMutableContextFromRoot(self.context), st.q0())
        st.iiwa_command.set_initial_position(st.iiwa_command.GetMyMutableContextFromRoot(self.context), st.q0())
        self.object_config = config
        X_WE = self.hand_pose()
        self.X_WE_cmd = X_WE
        self._ramp_from, self._ramp_t0 = X_WE, 0.0
        self.width_cmd = self.scenario.initial_gripper_width_m
        self._R_WE_start = X_WE.rotation()
        self._hold()
        self.set_object_wrench(np.zeros(6))
        self.simulator.Initialize()
        return self.observe(render=False)

    def hand_pose(self) -> RigidTransform:
        """Measured end-effector pose X_WE (the gripper's grasp frame)."""
        plant = self.station.plant
        return plant.CalcRelativeTransform(
            self._plant_context, plant.world_frame(), plant.GetFrameByName("grasp", self.station.wsg)
        )

    def gripper_width(self) -> float:
        """Measured finger opening in metres."""
        q = self.station.plant.GetPositions(self._plant_context, self.station.wsg)
        return float(q[0] + q[1])

    def object_pose(self) -> RigidTransform:
        """True object pose X_WO."""
        return self.station.plant.EvalBodyPoseInWorld(self._plant_context, self.station.object_body)

    # -- commands --------------------------------------------------------------------------------------------
    def _hold(self, X_WE_ref: RigidTransform | None = None) -> None:
        self._X_cmd_port.FixValue(self.context, self.X_WE_cmd if X_WE_ref is None else X_WE_ref)
        self._width_port.FixValue(self.context, np.array([self.width_cmd]))

    def _reference_at(self, time_s: float) -> RigidTransform:
        """The tracked setpoint at `time_s` on the ramp towards `X_WE_cmd` (the command itself once reached)."""
        s = (time_s - self._ramp_t0) / self.control_dt
        if not self.scenario.ramps_setpoints or s >= 1.0:
            return self.X_WE_cmd
        return ramp_point(self._ramp_from, self.X_WE_cmd, max(s, 0.0))

    def set_object_wrench(self, wrench_W: np.ndarray) -> None:
        """Apply a wrench [tau; f] (world frame, at the object's centre of mass) until changed."""
        self._wrench_port.FixValue(self.context, np.asarray(wrench_W, float))

    def command_setpoint(self, X_WE_cmd: RigidTransform, width_m: float) -> bool:
        """Set the global setpoint through the clamps; returns whether a clamp changed it."""
        clamped = clamp_setpoint(self.hand_pose(), X_WE_cmd, width_m, self.scenario.controller)
        now = float(self.context.get_time())
        self._ramp_from, self._ramp_t0 = self._reference_at(now), now
        self.X_WE_cmd, self.width_cmd = clamped.X_WE_cmd, clamped.width_m
        self._hold(self._reference_at(now + self.ik_dt))
        return clamped.clamped

    def apply_action(self, action: np.ndarray) -> bool:
        """Turn a relative action into a clamped setpoint; returns whether a clamp changed it."""
        X_WE_cmd, width = setpoint_from_action(self.hand_pose(), action)
        return self.command_setpoint(X_WE_cmd, width)

    def advance(self, duration_s: float | None = None) -> None:
        """Simulate for `duration_s` (default: one control period) holding the current commands."""
        dt = self.control_dt if duration_s is None else duration_s
        end = self.context.get_time() + dt
        if not self.scenario.ramps_setpoints:
            self.simulator.AdvanceTo(end)
            return
        # One IK period at a time, each led by the ramp's point at its end (the IK samples it at its start).
        now = self.context.get_time()
        while now < end - 1e-9:
            after = min(end, (np.floor(now / self.ik_dt + 1e-6) + 1.0) * self.ik_dt)
            self._hold(self._reference_at(after))
            self.simulator.AdvanceTo(after)
            now = after

    def step(self, action: np.ndarray, render: bool = True) -> Observation:
        """Apply `action`, simulate one control period, observe."""
        self.apply_action(action)
        self.advance()
        return self.observe(render=render)

    # -- observation -----------------------------------------------------------------------------------------
    def observe(self, render: bool = True) -> Observation:
        """The current observation; camera images only when `render` and the station has cameras."""
        st = self.station
        X_WE = self.hand_pose()
        width = self.gripper_width()
        obs = Observation(
            time_s=float(self.context.get_time()),
            q=st.plant.GetPositions(self._plant_context, st.iiwa).copy(),
            gripper_width_m=width,
            X_WE=X_WE,
            o_robot=robot_observation(X_WE, self._R_WE_start, width),
            X_WO=self.object_pose(),
        )
        if render and self.cameras:
            self.begin_render()
            obs.cameras = self.end_render()
        return obs

    @property
    def render_slots(self) -> int:
        """How many renders `begin_render` may have in flight before `end_render` must collect one."""
        return self._pool.slots if self._pool is not None else 1

    def begin_render(self) -> None:
        """Start rendering every camera at the current state (in the render processes, if any)."""
        if self._pool is not None:
            self._pool.submit(self.station.plant.GetPositions(self._plant_context))
        else:
            if self._rendered:
                raise RuntimeError("end_render() the previous images first")
            self._rendered.append({cam.name: self._render(cam.name) for cam in self.cameras})

    def end_render(self) -> dict[str, CameraFrame]:
        """The oldest images started by `begin_render` (waits for the render processes)."""
        if self._pool is not None:
            return {name: CameraFrame(*images) for name, images in self._pool.collect().items()}
        if not self._rendered:
            raise RuntimeError("begin_render() first")
        return self._rendered.popleft()

    def discard_renders(self) -> None:
        """Collect and drop every render still in flight."""
        if self._pool is not None:
            while self._pool.in_flight:
                self._pool.collect()
        self._rendered.clear()

    def close(self) -> None:
        """Stop the render processes, if any."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def _render(self, name: str) -> CameraFrame:
        d = self.station.diagram
        rgba = cast(Any, d.GetOutputPort(f"{name}_rgb").Eval(self.context)).data
        depth = cast(Any, d.GetOutputPort(f"{name}_depth_mm").Eval(self.context)).data
        label = None
        if self.scenario.render_labels:
            label = np.array(cast(Any, d.GetOutputPort(f"{name}_label").Eval(self.context)).data[:, :, 0], np.int16)
        return CameraFrame(
            rgb=np.array(rgba[:, :, :3], dtype=np.uint8),
            depth_mm=_clean_depth(np.array(depth[:, :, 0], dtype=np.uint16)),
            label=label,
        )


def _clean_depth(depth_mm: np.ndarray) -> np.ndarray:
    # Drake writes 65535 for "too far" and 0 for "too close"; our convention is 0 = no reading.
    depth_mm[depth_mm == np.iinfo(np.uint16).max] = 0
    return depth_mm
