"""Scripted experts: hand-designed policies on the true object state, in the same action space as policies.

- reach: static feedback, the setpoint is the target (the per-step clamps shape the motion);
- push box: dynamic state feedback, a phase machine (approach, push, retreat) with an integral of the box's yaw
  that squares it again after disturbances;
- push plate: static state feedback, a function of the current plate and hand positions (and the hand's start pose).
Each 10 Hz setpoint is tracked as a ramp over its control period (`ControllerConfig.setpoint_ramp`): the hand moves
at constant speed and a pushed object moves with it. Both push experts take small steps where precision matters
(tuned when a step ran as a ~30 ms burst that struck the object, which slid on).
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
LOW_TOL_M = 0.01  # the hand counts as "at push height" within this much above it
R_DOWN = R_OE_DOWN

# Push box
BOX_FINGER_WIDTH_M = 0.06  # fingers 6 cm apart: two contacts on the 8.9 cm back face
BOX_STANDOFF_M = 0.015  # descend this far behind the box
BOX_YAW_READY_RAD = np.deg2rad(6.0)  # descend once turned to within this (the elbow's limit leaves ~4 deg when
# the box has been pushed close to the robot)
BOX_LOST_M = 0.03  # hand this far off its place behind the box: approach again
BOX_PLACE_TOL_M = 0.006  # push only with the hand within this of its place across the push
BOX_PUSH_STEP_M = 0.008  # advance per step while pushing, and at most this far past the contact
BOX_FINISH_STEP_M = 0.003  # the same within `BOX_SLOW_ZONE_M` of the finish line
BOX_SLOW_ZONE_M = 0.03
BOX_YAW_KP, BOX_YAW_KI = 0.5, 0.5  # finger-line yaw = -(KP yaw + KI integral of yaw), 1/s for KI
BOX_YAW_I_MAX = np.deg2rad(5.0)  # anti-windup bound of the yaw integral (rad s)
BOX_LINE_YAW_MAX_RAD = np.deg2rad(10.0)
BOX_FINISH_MARGIN_M = 0.03  # push until the centre is this far past the finish line (a cloned policy that stops
# a centimetre early still crosses it)
BOX_YAW_DONE_RAD = np.deg2rad(1.0)  # and the box square to within this (the success threshold is 2 deg)
BOX_RETREAT_STEP_M = 0.01
BOX_RETREAT_STEPS = 5

# Push plate
GOAL_TOL_M = 0.004  # plate centre this close to the goal: stop (the success threshold is 1 cm)
HOME_TOL_M = 0.01  # the hand counts as back at its start pose within this
ORBIT_RADIUS_M = 0.145  # hand-to-centre distance while circling the plate: rim + finger + 1.5 cm
ORBIT_STEP_M = 0.015  # arc length per step while circling
ORBIT_MAX_BEARING_RAD = np.deg2rad(120.0)  # circle round at most this far; beyond, go over the plate
DESCEND_TOL_M = 0.015
GLIDE_SLOPE = 2.5  # height per horizontal distance on the way down to the ready point: over the rim (2.5 cm from it)
# the finger tips stay a centimetre above the plate
PUSH_LINE_TOL_M = 0.012  # the face is 4 cm wide: within this of the push line the contact stays on it
# A struck plate slides about 3x the hand's travel past contact (up to ~5 cm at full speed): step = d / 6
PUSH_STEP_DIVISOR, PUSH_STEP_MIN_M, PUSH_STEP_MAX_M = 6.0, 0.0015, 0.02


class Controller(Protocol):
    """Anything that picks actions: an expert, a learned policy, the teleop bridge.

    `uses_images`: whether `select_action` reads the camera images. Controllers that do not (the experts act on
    the true state) let a recorder render behind physics instead of waiting for each step's images.
    """

    done: bool
    uses_images: bool

    def reset(self) -> None: ...

    def select_action(self, obs: Observation) -> np.ndarray: ...


def down_pose(p_W: np.ndarray, yaw_rad: float) -> RigidTransform:
    """A hand pose at `p_W` pointing straight down, turned by `yaw_rad` about the world z axis."""
    return RigidTransform(RotationMatrix.MakeZRotation(yaw_rad) @ R_DOWN, p_W)


class ReachExpert:
    """Move the hand to the reach target and hold it there."""

    uses_images = False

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
    """Push the box in +x past the finish line and leave it square (yaw 0) despite disturbances.

    Dynamic state feedback: a phase machine and an integral of the box's yaw. The fingers, opened to
    `BOX_FINGER_WIDTH_M`, stand side by side behind the box; the leading finger (on the side of the back corner
    that sticks out furthest, the +y one for a positive yaw) is centred just inside that corner, so a push in +x
    turns the box back towards yaw 0 and a square box is pushed centred, on both fingers.
    - approach: fly at `SAFE_HEIGHT_M` to above a point `BOX_STANDOFF_M` behind the box, then descend;
    - push: advance `BOX_PUSH_STEP_M` per step (`BOX_FINISH_STEP_M` near the finish line) and at most that far past
      the contact, the finger line at yaw -(K_P yaw + K_I integral of yaw), which squares the box and removes a
      steady bias. If the hand is off its place (the box was pushed sideways), it first backs off and re-centres:
      pushing off-centre would turn the box the wrong way;
    - retreat, once the box has been `BOX_FINISH_MARGIN_M` past the line and square for `SETTLE_STEPS` steps:
      back off and up for `BOX_RETREAT_STEPS` steps, then hold there, `done` (approach again if disturbed).
    """

    uses_images = False

    def __init__(self, task: TaskConfig, nominal_W: tuple[float, float, float]) -> None:
        self.task = task
        length, width, _ = object_dimensions(task.object)
        self.back_corner_B = np.array([-length / 2.0, width / 2.0])  # the +y back corner in the box frame
        self.line_x = nominal_W[0] + (task.success.finish_line_x or 0.0)
        self.reset()

    def reset(self) -> None:
        self.phase = "approach"
        self.yaw_integral = 0.0  # rad s
        self.done = False
        self._last_time_s: float | None = None
        self._finished_steps = 0
        self._retreat_steps = 0
        self._retreat_goal = np.zeros(3)

    def place(self, p_box_W: np.ndarray, box_yaw: float) -> np.ndarray:
        """The hand's (x, y) touching the box: the leading finger 4.5 mm inside the leading back corner.

        4.5 mm is where the fingers' centres (4 cm off the hand's) meet a square box's 4.45 cm half width, so
        for yaw 0 this is the back face's centre.
        """
        side = 1.0 if box_yaw >= 0.0 else -1.0
        c, s = np.cos(box_yaw), np.sin(box_yaw)
        corner_B = self.back_corner_B * np.array([1.0, side])
        corner = p_box_W[:2] + np.array([c * corner_B[0] - s * corner_B[1], s * corner_B[0] + c * corner_B[1]])
        return np.array([corner[0] - FINGER_HALF_M, corner[1] - side * self.back_corner_B[1]])

    def select_action(self, obs: Observation) -> np.ndarray:
        p_box = obs.X_WO.translation()
        box_yaw = float(np.deg2rad(yaw_deg(obs.X_WO)))
        hand = obs.X_WE.translation()
        place = self.place(p_box, box_yaw)
        ready = place - np.array([BOX_STANDOFF_M, 0.0])
        gap = float(place[0] - hand[0])  # how far the hand is behind its contact position
        lateral = float(place[1] - hand[1])
        line_yaw = float(
            np.clip(
                -(BOX_YAW_KP * box_yaw + BOX_YAW_KI * self.yaw_integral), -BOX_LINE_YAW_MAX_RAD, BOX_LINE_YAW_MAX_RAD
            )
        )
        low = hand[2] < PUSH_HEIGHT_M + LOW_TOL_M / 2.0
        finished = p_box[0] > self.line_x + BOX_FINISH_MARGIN_M and abs(box_yaw) < BOX_YAW_DONE_RAD
        self._finished_steps = self._finished_steps + 1 if finished else 0  # held while the box comes to rest
        if self.phase == "retreat" and not finished:
            self.phase = "approach"  # disturbed on the way out: push again
            self._retreat_steps = 0
        if self.phase == "push" and (abs(lateral) > BOX_LOST_M or gap < -BOX_LOST_M or not low):
            self.phase = "approach"
        if self.phase == "push" and self._finished_steps >= SETTLE_STEPS:
            self.phase = "retreat"
        # Fingers side by side along y: the palm's y axis along +x, turned by the finger line's yaw.
        yaw = _nearest_half_turn(np.pi / 2.0 + line_yaw, hand_yaw(obs.X_WE))
        if self.phase == "approach":
            turned = abs(hand_yaw(obs.X_WE) - yaw) < BOX_YAW_READY_RAD  # the open fingers span 10 cm
            near = float(np.linalg.norm(hand[:2] - ready)) < DESCEND_TOL_M and turned
            goal = np.array([*ready, PUSH_HEIGHT_M if near else max(SAFE_HEIGHT_M, hand[2])])
            if near and low:
                self.phase = "push"
        if self.phase == "push":
            dt = 0.0 if self._last_time_s is None else obs.time_s - self._last_time_s
            self.yaw_integral = float(np.clip(self.yaw_integral + box_yaw * dt, -BOX_YAW_I_MAX, BOX_YAW_I_MAX))
            if abs(lateral) > BOX_PLACE_TOL_M:
                x = min(hand[0], place[0] - BOX_STANDOFF_M)  # clear of the box while re-centring
            else:
                # Each step is executed as a burst that jolts the box's yaw by ~1-2 deg at 8 mm: go gently over
                # the last stretch, where the yaw has to settle within the threshold.
                step = BOX_FINISH_STEP_M if p_box[0] > self.line_x - BOX_SLOW_ZONE_M else BOX_PUSH_STEP_M
                x = hand[0] + min(gap + step, max(step, gap - BOX_PUSH_STEP_M))
            goal = np.array([x, place[1], PUSH_HEIGHT_M])
        if self.phase == "retreat":
            if self._retreat_steps < BOX_RETREAT_STEPS:  # back off and up, then hold there (a pose to imitate)
                self._retreat_goal = np.array([hand[0] - BOX_RETREAT_STEP_M, hand[1], hand[2] + BOX_RETREAT_STEP_M])
                self._retreat_steps += 1
            goal = self._retreat_goal
            self.done = self._retreat_steps >= BOX_RETREAT_STEPS
        self._last_time_s = obs.time_s
        return action_from_setpoint(obs.X_WE, down_pose(goal, yaw), BOX_FINGER_WIDTH_M)


class PushPlateExpert:
    """Push the plate's centre onto the goal with the closed fingers' flat face (static state feedback).

    With e = goal - plate, d = |e| and u = e / d, the hand's face normal is u and its place is behind the plate on
    the line through it. The action is a function of the current plate and hand positions (and of the hand's start
    pose, the same in every episode) only, by region:
    - plate within `GOAL_TOL_M` of the goal: go back to the hand's start pose (the same in every episode), straight
      up first, and hold there; `done` once there for `SETTLE_STEPS` steps. A plate pushed off the goal afterwards
      is then pushed back from where every demonstration starts, not from wherever the last push left the hand;
    - hand low and on the push line: push, advancing `push_step(d)` per step and at most that far past the contact
      point; steps shrink with d (a step run as a burst strikes the plate, which slides on about three times the
      hand's travel past contact);
    - hand low, beside or behind the plate: circle it at `ORBIT_RADIUS_M` towards the push line;
    - hand low in front of the plate (between it and the goal): lift to `SAFE_HEIGHT_M`;
    - hand high: fly towards the push line's orbit point, down a steep glide slope onto it.
    """

    uses_images = False

    def __init__(self, task: TaskConfig, nominal_W: tuple[float, float, float]) -> None:
        self.task = task
        self.radius = object_dimensions(task.object)[0] / 2.0
        self.contact = self.radius + FINGER_HALF_M  # hand-to-centre distance when the fingers touch the rim
        self.goal = np.asarray(push_goal_W(task, nominal_W))
        self.reset()

    def reset(self) -> None:
        self.done = False
        self._settled = 0
        self._home: RigidTransform | None = None  # the hand's pose at the episode's first step

    def select_action(self, obs: Observation) -> np.ndarray:
        if self._home is None:
            self._home = obs.X_WE
        plate = obs.X_WO.translation()[:2]
        hand = obs.X_WE.translation()
        low = hand[2] < PUSH_HEIGHT_M + LOW_TOL_M
        to_goal = self.goal - plate
        dist = float(np.linalg.norm(to_goal))
        if dist < GOAL_TOL_M:
            # There (the push line is ill-defined this close): straight up clear of the plate, then home.
            home = self._home.translation()
            at_home = float(np.linalg.norm(hand - home)) < HOME_TOL_M
            self._settled = self._settled + 1 if at_home else 0
            self.done = self._settled >= SETTLE_STEPS
            if hand[2] < SAFE_HEIGHT_M - LOW_TOL_M:
                return action_from_setpoint(
                    obs.X_WE, down_pose(np.array([*hand[:2], SAFE_HEIGHT_M]), hand_yaw(obs.X_WE)), 0.0
                )
            return action_from_setpoint(obs.X_WE, self._home, 0.0)
        self._settled = 0
        self.done = False
        u = to_goal / dist
        yaw = _nearest_half_turn(float(np.arctan2(u[1], u[0])) - np.pi / 2.0, hand_yaw(obs.X_WE))
        goal = self._setpoint(plate, u, dist, hand, low)
        return action_from_setpoint(obs.X_WE, down_pose(goal, yaw), 0.0)

    def _setpoint(self, plate: np.ndarray, u: np.ndarray, dist: float, hand: np.ndarray, low: bool) -> np.ndarray:
        """The hand's next position for a plate `dist` from the goal in direction `u`."""
        ready_xy = plate - ORBIT_RADIUS_M * u
        if not low:
            # Down a glide slope onto the ready point: the height asked for falls with the distance still to go,
            # so the approach is a continuous function of the hand's position (no height switch to imitate).
            d = float(np.linalg.norm(hand[:2] - ready_xy))
            glide = PUSH_HEIGHT_M + GLIDE_SLOPE * max(0.0, d - DESCEND_TOL_M)
            return np.array([*ready_xy, min(glide, max(SAFE_HEIGHT_M, hand[2]))])
        rel = hand[:2] - plate
        behind = -float(np.dot(rel, u))  # how far behind the centre the hand is, along the push line
        lateral = _cross(u, rel)  # signed distance of the hand from the push line
        if abs(lateral) < PUSH_LINE_TOL_M and behind > self.radius:
            step = push_step(dist)
            along = max(self.contact - step, behind - step)
            return np.array([*(plate - along * u), PUSH_HEIGHT_M])
        bearing = float(np.arctan2(lateral, behind))  # 0: on the push line, behind the plate
        if abs(bearing) < ORBIT_MAX_BEARING_RAD:
            r = float(np.hypot(behind, lateral))
            r_next = r + float(np.clip(ORBIT_RADIUS_M - r, -ORBIT_STEP_M, ORBIT_STEP_M))
            b = bearing - float(np.clip(bearing, -ORBIT_STEP_M / r_next, ORBIT_STEP_M / r_next))
            xy = plate + r_next * (-np.cos(b) * u + np.sin(b) * _perp(u))
            return np.array([*xy, PUSH_HEIGHT_M])
        return np.array([hand[0], hand[1], SAFE_HEIGHT_M])  # in front of the plate: up, then over it


def push_step(dist_m: float) -> float:
    """How far the hand advances per push step, and at most past the contact point, `dist_m` from the goal."""
    return float(np.clip(dist_m / PUSH_STEP_DIVISOR, PUSH_STEP_MIN_M, PUSH_STEP_MAX_M))


def hand_yaw(X_WE: RigidTransform) -> float:
    """The yaw of a down-pointing hand pose (inverse of `down_pose`'s yaw)."""
    y_W = X_WE.rotation().matrix()[:, 1]
    return float(np.arctan2(-y_W[0], y_W[1]))


def _nearest_half_turn(yaw: float, reference: float) -> float:
    """`yaw` plus a multiple of pi, nearest `reference`: the symmetric fingers work the same after a half turn."""
    return float(reference + (yaw - reference + np.pi / 2.0) % np.pi - np.pi / 2.0)


def _perp(u: np.ndarray) -> np.ndarray:
    """`u` turned by +90 degrees about world z."""
    return np.array([-u[1], u[0]])


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    """z component of the planar cross product a x b."""
    return float(a[0] * b[1] - a[1] * b[0])


def expert_for(task: TaskConfig, nominal_W: tuple[float, float, float]) -> Controller:
    """The scripted expert of `task`."""
    if task.kind in ("reach_t", "reach_tr"):
        return ReachExpert(task)
    if task.kind == "push_box":
        return PushBoxExpert(task, nominal_W)
    return PushPlateExpert(task, nominal_W)
