"""Move the hand of an arm behind the LCM driver by a small offset and report where it was and where it is: the
simplest check that a real setup is wired right (`vmc robot jog`)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydrake.lcm import DrakeLcm
from pydrake.math import RigidTransform, RotationMatrix

from sim.lcm.hand_kinematics import HandKinematics
from sim.lcm.iiwa_arm import IiwaArm
from sim.lcm.wsg_gripper import WsgGripper

MAX_OFFSET_M = 0.10  # per axis
MAX_YAW_DEG = 20.0
SETTLED_RAD = 5e-4  # every joint this close to its target: arrived
SETTLED_MM = 0.5  # the fingers this close to their target, or stopped on something: arrived


@dataclass
class Jog:
    """Where the hand was, where it was sent and where it is (world frame), and the joints before and after."""

    before: RigidTransform
    target: RigidTransform
    after: RigidTransform
    q_before: np.ndarray
    q_after: np.ndarray


def check_offset(dp_W: np.ndarray, dyaw_deg: float) -> None:
    """ValueError for an offset larger than a jog may move."""
    if np.any(np.abs(dp_W) > MAX_OFFSET_M) or abs(dyaw_deg) > MAX_YAW_DEG:
        raise ValueError(f"a jog moves at most {MAX_OFFSET_M} m per axis and {MAX_YAW_DEG} degrees of yaw")


def jog(
    lcm: DrakeLcm,
    arm: IiwaArm,
    kinematics: HandKinematics,
    dp_W: np.ndarray,
    dyaw_deg: float = 0.0,
    timeout_s: float = 30.0,
) -> Jog:
    """Move the hand by `dp_W` (metres, world frame) and `dyaw_deg` about the world's z, through joint steps the
    arm client limits; returns once every joint has arrived."""
    dp_W = np.asarray(dp_W, float)
    check_offset(dp_W, dyaw_deg)
    arm.wait_for_status(timeout_s)
    q_before = arm.measured
    before = kinematics.hand_pose(q_before)
    rotation = RotationMatrix.MakeZRotation(np.deg2rad(dyaw_deg)) @ before.rotation()
    target = RigidTransform(rotation, before.translation() + dp_W)
    q_target = kinematics.joints_for(target, q_before)
    arm.wait_for_status(timeout_s)  # the first solve loads the solver: take in what arrived meanwhile
    deadline = time.monotonic() + timeout_s
    while not (arm.setpoint is not None and np.allclose(arm.measured, q_target, atol=SETTLED_RAD)):
        if time.monotonic() > deadline:
            raise TimeoutError(f"the arm did not reach the jog's target in {timeout_s:g} s")
        lcm.HandleSubscriptions(10)
        arm.command(q_target)
    q_after = arm.measured
    return Jog(before, target, kinematics.hand_pose(q_after), q_before, q_after)


@dataclass
class Grip:
    """The fingers' opening before, asked for and after (metres), and the force the gripper reported after."""

    before_m: float
    target_m: float
    after_m: float
    force_n: float


def grip(lcm: DrakeLcm, gripper: WsgGripper, width_m: float, timeout_s: float = 10.0) -> Grip:
    """Open or close the fingers to `width_m`; returns once they are there or stopped on an object."""
    gripper.wait_for_status(timeout_s)
    before = gripper.width_m
    gripper.command(width_m)
    deadline = time.monotonic() + timeout_s
    moved = False
    while True:
        if time.monotonic() > deadline:
            raise TimeoutError(f"the gripper did not reach {width_m} m in {timeout_s:g} s")
        lcm.HandleSubscriptions(10)
        gripper.poll()
        status = gripper.status
        assert status is not None
        moved = moved or (gripper.pending is None and abs(status.actual_speed_mm_per_s) > 0)
        there = abs(1000.0 * (gripper.width_m - width_m)) < SETTLED_MM
        if gripper.pending is None and (there or (moved and status.actual_speed_mm_per_s == 0)):
            return Grip(before, width_m, gripper.width_m, abs(float(status.actual_force)))
