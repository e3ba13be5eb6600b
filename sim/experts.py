"""Scripted experts: hand-designed policies on the true object state, in the same action space as policies.

- reach: static feedback, the setpoint is the target (the per-step clamps shape the motion);
- push box: dynamic state feedback, a phase machine (approach, push, retreat) with an integral of the box's yaw
  that squares it again after disturbances;
- push plate: static state feedback, one continuous function of the current plate and hand positions.
In the push tasks each 10 Hz setpoint is tracked as a ramp over its control period (`Scenario.ramps_setpoints`): the
hand moves at constant speed and a pushed object moves with it. Both push experts take small steps where precision
matters.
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
GOAL_TOL_M = 0.006  # plate centre this close to the goal and the hand still: done (the success threshold is 1 cm)
HOLD_START_M, HOLD_FULL_M = 0.004, 0.0015  # the hand lifts clear of the plate as its centre comes from this close
HOLD_LIFT_M, HOLD_CLEAR_M = 0.03, 0.01  # to the goal to this close: this far up (tips 1.7 cm over the rim) and out
HOLD_LATCH_M = (0.003, 0.01)  # a hand lifted past the first of these goes on up, fully from the sum: the lift
# completes once begun (fingers in contact stop the plate, and a half-lifted hand would rest on the rim) ...
HOLD_KEEP_M = (0.007, 0.005)  # ... and holds while the plate is this close to the goal (fully within the second)
PUSH_MIN_M = 0.003  # the least push depth: the plate moves (its sliding friction holds it against less)
HOLD_OVER_FROM = 0.8  # once lifted this fraction of HOLD_LIFT_M, the holding hand moves in over the plate's centre
ORBIT_RADIUS_M = 0.145  # hand-to-centre distance while going round the plate: rim + finger + 1.5 cm
ORBIT_LIFT_M = 0.025  # going round, the hand is this far up (tips 1.2 cm over the rim): a radius short by a
# centimetre passes over the plate instead of dragging it round
ORBIT_DOWN_RAD, ORBIT_UP_RAD = np.deg2rad(15.0), np.deg2rad(30.0)  # the lift fades in between these bearings
OVER_RIM_M = (0.005, 0.01, 0.005)  # a hand up past the rim (the second two: lifted this far, fully from the sum)
# within the first of the rim's outside stays up and moves out beyond it before it comes down
ORBIT_STEP_M = 0.012  # arc length per step going round (about the 4 degree per-step turn of the hand)
RADIAL_STEP_M = 0.01  # the most the hand-to-centre distance changes per step
PUSH_CONE_RAD = np.deg2rad(30.0)  # pushing fades out this far off the push line, going round takes over
PUSH_GAIN, PUSH_STEP_MAX_M = 0.5, 0.02  # push depth past contact: this fraction of the distance to go, at most this
BEARING_FADE_M = 0.015  # closer than this to the goal, the push line is ill-defined: stop going round
STILL_M = 0.002  # the hand moving less than this per step counts as still
PLATE_YAW_LIMIT_RAD = np.deg2rad(150.0)  # the hand's yaw (0 in the start pose) stays within this (wrist: 175 deg)
DESCEND_TOL_M = 0.015
GLIDE_SLOPE = 2.5  # height per horizontal distance on the way down to the ready point: over the rim (2.5 cm from it)
# the finger tips stay a centimetre above the plate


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
        target = reach_target(obs.object_pose(), self.height)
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
        p_box = obs.object_pose().translation()
        box_yaw = float(np.deg2rad(yaw_deg(obs.object_pose())))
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
    """Push the plate's centre onto the goal with the closed fingers, as one continuous function of the state.

    With e = goal - plate, d = |e| and u = e / d, the hand's bearing b is its angle round the plate from the push
    line's back (0: right behind the plate, opposite the goal) and r its distance from the plate's centre. The
    fingers always face the plate's centre, so a push moves the plate away from the hand:
    - hand high (the start): fly towards the ready point `ORBIT_RADIUS_M` behind the plate, down a steep glide slope
      onto it (the height asked for falls with the distance still to go);
    - hand low: the bearing goes towards 0 by up to `ORBIT_STEP_M` of arc per step, and r towards a blend of
      contact minus the push depth (on the push line) and `ORBIT_RADIUS_M` (off it), by how far off the line the
      hand is (`PUSH_CONE_RAD`). Going round, the hand is lifted `ORBIT_LIFT_M` over the rim (it comes down
      between `ORBIT_UP_RAD` and `ORBIT_DOWN_RAD` off the line, still outside the rim): a radius a centimetre short
      passes over the plate instead of dragging it; a hand up over the rim stays up until it is out past it (a
      plate pushed under it). Near the goal (`BEARING_FADE_M`), where the push line turns with every millimetre,
      the hand stops going round and pushes where it is; the push depth falls with d (never below `PUSH_MIN_M`),
      and from `HOLD_START_M` to `HOLD_FULL_M` the hand lifts `HOLD_LIFT_M` and backs `HOLD_CLEAR_M` off the rim;
      a lift once begun completes (`HOLD_LATCH_M`: the lifted hand's own height holds it up while the plate is
      within `HOLD_KEEP_M`), so the hand comes to rest over the plate, never low against its rim. Holding (hand up,
      clear of the plate) and pushing (hand down, against the rim) lie far apart in the hand's own state, so a
      cloned policy does not average them into a hand that nudges the plate off the goal. A plate pushed off the
      goal leaves the lifted hand over it: off the new push line it moves out past the rim at `ORBIT_LIFT_M` and
      goes round; near the line it counts as high, flies to the ready point and comes down, as at the start.
    No region switches beyond high/low (where "low" rises with the lift): a cloned policy has no decision boundary
    to average across.
    `done` once the plate is within `GOAL_TOL_M` of the goal and the hand still for `SETTLE_STEPS` steps.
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
        self._last_hand: np.ndarray | None = None

    def select_action(self, obs: Observation) -> np.ndarray:
        plate = obs.object_pose().translation()[:2]
        hand = obs.X_WE.translation()
        to_goal = self.goal - plate
        dist = float(np.linalg.norm(to_goal))
        rel = hand[:2] - plate
        # At the goal itself the push line is undefined: take the one through the hand.
        u = to_goal / dist if dist > 1e-6 else -rel / max(float(np.linalg.norm(rel)), 1e-9)
        still = self._last_hand is not None and float(np.linalg.norm(hand - self._last_hand)) < STILL_M
        self._last_hand = hand.copy()
        self._settled = self._settled + 1 if dist < GOAL_TOL_M and still else 0
        self.done = self._settled >= SETTLE_STEPS
        goal_xy, face = self._setpoint(plate, u, dist, hand)
        if face is None:  # over the plate's centre, where "facing the centre" has no direction: keep the yaw
            yaw = hand_yaw(obs.X_WE)
        else:
            yaw = _nearest_half_turn(float(np.arctan2(face[1], face[0])) - np.pi / 2.0, hand_yaw(obs.X_WE))
        yaw = float(np.clip(yaw, -PLATE_YAW_LIMIT_RAD, PLATE_YAW_LIMIT_RAD))  # going round must not wind the wrist up
        return action_from_setpoint(obs.X_WE, down_pose(goal_xy, yaw), 0.0)

    def _setpoint(
        self, plate: np.ndarray, u: np.ndarray, dist: float, hand: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The hand's next position, and the direction its fingers face (towards the plate's centre; None over it:
        keep the yaw)."""
        hold = float(np.clip((HOLD_START_M - dist) / (HOLD_START_M - HOLD_FULL_M), 0.0, 1.0))
        keep = float(np.clip((HOLD_KEEP_M[0] - dist) / (HOLD_KEEP_M[0] - HOLD_KEEP_M[1]), 0.0, 1.0))
        latch = float(np.clip((hand[2] - PUSH_HEIGHT_M - HOLD_LATCH_M[0]) / HOLD_LATCH_M[1], 0.0, 1.0))
        hold = max(hold, keep * latch)
        rel = hand[:2] - plate
        r = max(float(np.linalg.norm(rel)), 1e-6)
        bearing = float(np.arctan2(_cross(-u, rel), float(np.dot(-u, rel))))
        # Off the push line (and not near the goal, where the line turns with every millimetre) the hand is lifted
        # over the rim; a hand up over the rim (a plate pushed under it) stays up until it is out past the rim.
        off_line = float(np.clip((abs(bearing) - ORBIT_DOWN_RAD) / (ORBIT_UP_RAD - ORBIT_DOWN_RAD), 0.0, 1.0))
        fade = min(1.0, dist / BEARING_FADE_M)
        over_rim = float(np.clip((self.contact + OVER_RIM_M[0] - r) / OVER_RIM_M[0], 0.0, 1.0))
        over_rim *= float(np.clip((hand[2] - PUSH_HEIGHT_M - OVER_RIM_M[1]) / OVER_RIM_M[2], 0.0, 1.0))
        lift = max(HOLD_LIFT_M * hold, ORBIT_LIFT_M * max(off_line * fade, over_rim))
        # A hand coming down onto the line from going round still counts as low: it goes on down where it is.
        coming_down = float(np.clip(abs(bearing) / ORBIT_DOWN_RAD, 0.0, 1.0))
        if hand[2] >= PUSH_HEIGHT_M + max(lift, ORBIT_LIFT_M * coming_down * fade) + LOW_TOL_M:
            ready_xy = plate - ORBIT_RADIUS_M * u
            d = float(np.linalg.norm(hand[:2] - ready_xy))
            glide = PUSH_HEIGHT_M + GLIDE_SLOPE * max(0.0, d - DESCEND_TOL_M)
            return np.array([*ready_xy, min(glide, max(SAFE_HEIGHT_M, hand[2]))]), u
        turn = float(np.clip(bearing, -ORBIT_STEP_M / r, ORBIT_STEP_M / r)) * fade
        bearing_next = bearing - turn
        on_line = max(0.0, 1.0 - abs(bearing) / PUSH_CONE_RAD)
        push = max(min(PUSH_GAIN * dist, PUSH_STEP_MAX_M), PUSH_MIN_M) * (1.0 - hold) - HOLD_CLEAR_M * hold
        r_goal = on_line * (self.contact - push) + (1.0 - on_line) * ORBIT_RADIUS_M
        r_goal += over_rim * max(0.0, self.contact + OVER_RIM_M[0] - r_goal)  # out past the rim first
        # Holding, the lifted hand moves in over the centre: a plate pushed off the goal then leaves it above the
        # plate, and the way to the ready point behind it turns smoothly with the push's direction (from beside
        # the plate it would flip to the far side with a millimetre across the goal).
        lifted = float(np.clip((hand[2] - PUSH_HEIGHT_M) / HOLD_LIFT_M, 0.0, 1.0))
        over = hold * float(np.clip((lifted - HOLD_OVER_FROM) / (1.0 - HOLD_OVER_FROM), 0.0, 1.0))
        r_goal = (1.0 - over) * r_goal
        r_next = max(0.0, r + float(np.clip(r_goal - r, -RADIAL_STEP_M, RADIAL_STEP_M)))
        c, s = np.cos(bearing_next), np.sin(bearing_next)
        out = np.array([-u[0] * c + u[1] * s, -u[0] * s - u[1] * c])  # -u turned by the new bearing
        face = None if r < self.radius else -out
        return np.array([*(plate + r_next * out), PUSH_HEIGHT_M + lift]), face


def hand_yaw(X_WE: RigidTransform) -> float:
    """The yaw of a down-pointing hand pose (inverse of `down_pose`'s yaw)."""
    y_W = X_WE.rotation().matrix()[:, 1]
    return float(np.arctan2(-y_W[0], y_W[1]))


def _nearest_half_turn(yaw: float, reference: float) -> float:
    """`yaw` plus a multiple of pi, nearest `reference`: the symmetric fingers work the same after a half turn."""
    return float(reference + (yaw - reference + np.pi / 2.0) % np.pi - np.pi / 2.0)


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
