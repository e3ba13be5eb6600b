"""Scripted experts: hand-designed policies on the true object state, in the same action space as policies.

- reach: static feedback, the setpoint is the target (the per-step clamps shape the motion);
- push box: dynamic state feedback, a phase machine (approach, descend, push, retreat) with an integral term that
  steers the box back onto its line after disturbances;
- push plate: static state feedback, a function of the current plate and hand positions only.
All return `action_from_setpoint(...)` of a global setpoint, and set `done` once the task is achieved and settled.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from sim.commands import action_from_setpoint
from sim.objects import object_dimensions
from sim.simulation import Observation
from sim.task_runtime import R_OE_DOWN, push_goal_W, reach_target, yaw_deg
from sim.tasks import TaskConfig

PUSH_HEIGHT_M = 0.047  # grasp-frame height while pushing: finger tips (4 cm below it) 7 mm above the table
SAFE_HEIGHT_M = 0.15  # height for moving over objects
FINGER_HALF_M = 0.01  # half the fingers' thickness along the palm's y axis
SETTLE_STEPS = 3
R_DOWN = R_OE_DOWN


class Controller(Protocol):
    """Anything that picks actions: an expert, a learned policy, the teleop bridge."""

    done: bool

    def reset(self) -> None: ...

    def select_action(self, obs: Observation) -> np.ndarray: ...


def down_pose(p_W: np.ndarray, yaw_rad: float) -> RigidTransform:
    """A hand pose at `p_W` pointing straight down, turned by `yaw_rad` about the world z axis."""
    return RigidTransform(RotationMatrix.MakeZRotation(yaw_rad) @ R_DOWN, p_W)


class ReachExpert:
    """Move the hand to the reach target and hold it there."""

    def __init__(self, task: TaskConfig) -> None:
        self.task = task
        self.height = object_dimensions(task.object)[2]
        self.done = False
        self._settled = 0

    def reset(self) -> None:
        self.done = False
        self._settled = 0

    def select_action(self, obs: Observation) -> np.ndarray:
        target = reach_target(obs.X_WO, self.height)
        d_t = float(np.linalg.norm(obs.X_WE.translation() - target.translation()))
        d_r = float((target.rotation().inverse() @ obs.X_WE.rotation()).ToAngleAxis().angle())
        self._settled = self._settled + 1 if d_t < 0.003 and np.rad2deg(d_r) < 0.5 else 0
        self.done = self._settled >= SETTLE_STEPS
        return action_from_setpoint(obs.X_WE, target, 0.0)


class PushBoxExpert:
    """Push the box in +x past the finish line, keeping its yaw at zero despite disturbances."""

    def __init__(self, task: TaskConfig, nominal_W: tuple[float, float, float]) -> None:
        self.task = task
        self.dims = object_dimensions(task.object)
        self.line_x = nominal_W[0] + (task.success.finish_line_x or 0.0)
        self.line_y = nominal_W[1]
        self.reset()

    def reset(self) -> None:
        self.phase = "approach"
        self.integral_y = 0.0
        self.done = False
        self._settled = 0

    def select_action(self, obs: Observation) -> np.ndarray:
        p_box = obs.X_WO.translation()
        yaw = np.deg2rad(yaw_deg(obs.X_WO))
        back = p_box[0] - self.dims[0] / 2.0 - 0.02  # a little behind the box's back face
        hand = obs.X_WE.translation()
        hand_yaw = np.pi / 2.0  # fingers side by side along y: two contacts keep the box square
        width = 0.06
        if self.phase == "approach":
            goal = np.array([back - 0.03, p_box[1], SAFE_HEIGHT_M])
            if np.linalg.norm(hand[:2] - goal[:2]) < 0.01:
                self.phase = "descend"
        if self.phase == "descend":
            goal = np.array([back - 0.03, p_box[1], PUSH_HEIGHT_M])
            if abs(hand[2] - PUSH_HEIGHT_M) < 0.005:
                self.phase = "push"
        if self.phase == "push":
            # Dynamic feedback: the integral of the box's lateral error bends the push; yaw follows the hand.
            err_y = self.line_y - p_box[1]
            self.integral_y = float(np.clip(self.integral_y + err_y * 0.1, -0.05, 0.05))
            lateral = 0.5 * err_y + 0.5 * self.integral_y
            goal = np.array([hand[0] + 0.015, p_box[1] + lateral - 0.3 * yaw * 0.0, PUSH_HEIGHT_M])
            hand_yaw = np.pi / 2.0 - 1.0 * yaw * 0.0
            if p_box[0] > self.line_x + 0.01 and abs(np.rad2deg(yaw)) < 1.0:
                self.phase = "retreat"
        if self.phase == "retreat":
            goal = np.array([hand[0] - 0.05, hand[1], SAFE_HEIGHT_M])
            self._settled += 1
            self.done = self._settled >= 5
        return action_from_setpoint(obs.X_WE, down_pose(goal, hand_yaw), width)


class PushPlateExpert:
    """Push the plate's centre onto the goal with the closed fingers' flat side (static state feedback)."""

    def __init__(self, task: TaskConfig, nominal_W: tuple[float, float, float]) -> None:
        self.task = task
        self.radius = object_dimensions(task.object)[0] / 2.0
        self.goal = np.asarray(push_goal_W(task, nominal_W))
        self.done = False
        self._settled = 0

    def reset(self) -> None:
        self.done = False
        self._settled = 0

    def select_action(self, obs: Observation) -> np.ndarray:
        plate = obs.X_WO.translation()[:2]
        hand = obs.X_WE.translation()
        to_goal = self.goal - plate
        dist = float(np.linalg.norm(to_goal))
        u = to_goal / dist if dist > 1e-6 else np.array([1.0, 0.0])
        # The closed fingers' flat face (half thickness FINGER_HALF_M) faces the push direction u.
        yaw = _wrap(np.arctan2(u[1], u[0]) - np.pi / 2.0)
        contact = plate - (self.radius + FINGER_HALF_M) * u
        ready = plate - (self.radius + FINGER_HALF_M + 0.03) * u
        along = float(np.dot(hand[:2] - plate, u))
        lateral = float(np.linalg.norm((hand[:2] - plate) - along * u))
        low = hand[2] < PUSH_HEIGHT_M + 0.01
        if dist < 0.003:
            self._settled += 1
            goal = np.array([*(plate - (self.radius + FINGER_HALF_M + 0.02) * u), PUSH_HEIGHT_M])
        elif low and along < -(self.radius + 0.005) and lateral < 0.01:
            self._settled = 0
            goal = np.array([*(contact + float(np.clip(0.5 * dist - 0.003, -0.005, 0.01)) * u), PUSH_HEIGHT_M])
        elif float(np.linalg.norm(hand[:2] - ready)) < 0.01:
            self._settled = 0
            goal = np.array([*ready, PUSH_HEIGHT_M])
        elif low:
            self._settled = 0
            goal = np.array([hand[0], hand[1], SAFE_HEIGHT_M])  # up first, clear of the plate
        else:
            self._settled = 0
            goal = np.array([*ready, SAFE_HEIGHT_M])
        self.done = self._settled >= SETTLE_STEPS
        return action_from_setpoint(obs.X_WE, down_pose(goal, yaw), 0.0)


def _wrap(angle: float) -> float:
    """Angle wrapped to [-pi/2, pi/2): the hand is symmetric under a half turn, so pick the nearer."""
    return float((angle + np.pi / 2.0) % np.pi - np.pi / 2.0)


def expert_for(task: TaskConfig, nominal_W: tuple[float, float, float]) -> Controller:
    """The scripted expert of `task`."""
    if task.kind in ("reach_t", "reach_tr"):
        return ReachExpert(task)
    if task.kind == "push_box":
        return PushBoxExpert(task, nominal_W)
    return PushPlateExpert(task, nominal_W)
