"""Rollouts of a trained policy on the real robot (a `sim.robot.Robot`: in practice `sim.lcm.station.LcmStation`).

Nobody knows where the real object is, so nothing here places it or judges the outcome: the operator puts the object
where an episode starts, and says at the end whether it succeeded (`label`). An episode runs the policy at the
scenario's control rate, paced by the robot's own clock, until the task's time limit, the operator's stop
(`stop_requested`, Ctrl-C in `vmc eval --robot lcm`) or a station fault (a stale status, an external torque), and
can be recorded as an episode without ground truth, with the policy's keypoints, for replay.

Policies that read the object's true pose (gt_2d, gt_3d) and policies whose camera the robot lacks are refused
(`RobotRefusal`) before anything is commanded.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ml.evaluation.rollouts import KEYPOINT_CAMERAS_ATTR, KEYPOINTS_KEY
from ml.policies.representation_configs import KINDS, representation_of
from ml.policies.runtime import Policy
from sim.lcm.iiwa_arm import ArmFault
from sim.recorder import EpisodeRecording
from sim.robot import Robot
from sim.simulation import Observation
from sim.station import CameraSpec
from sim.task_runtime import ObjectConfig

FAULT = "fault: "  # how a fault's termination starts
TIME_LIMIT, STOPPED = "time_limit", "stopped"


class RobotRefusal(ValueError):
    """A policy this robot cannot run, and why: said before the robot moves."""


@dataclass
class RobotEpisode:
    """One episode on the robot: where the operator was asked to put the object, how it ended, the label."""

    index: int
    config: ObjectConfig
    seed: int  # the test configuration's draw (as the simulated evaluation's rollout i)
    success: bool
    termination: str  # time_limit | stopped | fault: <why>
    steps: int  # policy actions applied
    time_s: float  # on the robot's clock, from the episode's start
    wall_time_s: float
    path: Path | None = None

    @property
    def ran(self) -> bool:
        """Whether the policy commanded anything (a fault before its first action leaves nothing to judge)."""
        return self.steps > 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "x": self.config.x,
            "y": self.config.y,
            "yaw_deg": self.config.yaw_deg,
            "success": self.success,
            "termination": self.termination,
            "steps": self.steps,
            "time_s": self.time_s,
            "wall_time_s": self.wall_time_s,
            "path": None if self.path is None else str(self.path),
        }


def image_representations() -> list[str]:
    """The representations whose z comes from camera images: what a robot without ground truth can run."""
    return [kind for kind in KINDS if representation_of(kind).uses_camera_images]


def policy_cameras(policy: Policy) -> list[CameraSpec]:
    """The camera(s) the policy reads, at the resolution it was trained on (none for a ground-truth policy)."""
    if not policy.uses_images:
        return []
    second = policy.model.second_camera
    return [policy.model.camera] + ([second] if second is not None else [])


def check_policy(policy: Policy) -> None:
    """Refuse a policy that reads the object's true pose (gt_2d, gt_3d): a real robot has none."""
    kinds = sorted(
        {m.config.representation.kind for m in policy.members if not m.config.representation.uses_camera_images}
    )
    if kinds:
        raise RobotRefusal(
            f"a real robot has no ground truth: this policy's representation {', '.join(kinds)} reads the object's "
            "true pose, which only the simulation knows; evaluate a policy of an image representation on the robot "
            f"({', '.join(image_representations())})"
        )


def check_cameras(policy: Policy, cameras: list[CameraSpec], frames: dict[str, Any] | None = None) -> None:
    """Refuse when the robot's `cameras` (and, given, an observation's `frames`) lack a camera of the policy at the
    resolution it was trained on."""
    have = {c.name: c for c in cameras}
    missing = []
    for cam in policy_cameras(policy):
        spec = have.get(cam.name)
        if spec is None:
            missing.append(f"camera {cam.name!r} ({cam.width}x{cam.height}): not among the station's cameras")
        elif (spec.width, spec.height) != (cam.width, cam.height):
            missing.append(
                f"camera {cam.name!r} at {cam.width}x{cam.height}: the station's is {spec.width}x{spec.height}"
            )
        elif frames is not None and cam.name not in frames:
            missing.append(f"camera {cam.name!r}: the station gives no images of it")
        elif frames is not None and frames[cam.name].rgb.shape[:2] != (cam.height, cam.width):
            h, w = frames[cam.name].rgb.shape[:2]
            missing.append(f"camera {cam.name!r} at {cam.width}x{cam.height}: its images are {w}x{h}")
    if missing:
        there = ", ".join(f"{c.name} ({c.width}x{c.height})" for c in cameras) or "none"
        raise RobotRefusal(f"the policy needs {'; '.join(missing)} (the station's cameras: {there})")


def check_robot(robot: Robot, policy: Policy, config: ObjectConfig) -> None:
    """`check_policy` and `check_cameras` against the started robot's images; nothing is commanded."""
    check_policy(policy)
    check_cameras(policy, robot.cameras)
    if policy.uses_images:
        robot.reset(config)  # the real robot only waits for its drivers
        try:
            check_cameras(policy, robot.cameras, robot.observe(render=True).cameras)
        except RobotRefusal as exc:
            raise RobotRefusal(f"{exc}: {robot.fault}" if robot.fault else str(exc)) from None


def run_robot_episode(
    robot: Robot,
    policy: Policy,
    config: ObjectConfig,
    *,
    index: int,
    seed: int,
    label: Callable[[str], bool],
    stop_requested: Callable[[], bool] = lambda: False,
    record_to: Path | None = None,
    attrs: dict[str, Any] | None = None,
) -> RobotEpisode:
    """Run `policy` on `robot` from where the operator put the object (`config`, for the record) until the task's
    time limit, `stop_requested()` or a fault; then `label(termination)` asks whether it succeeded (not asked when
    a fault came before the policy's first action). With `record_to`, every step is written there as an episode
    (deleted when nothing ran or the episode raised)."""
    started = time.perf_counter()
    limit_s = robot.scenario.task.time_limit_s
    max_steps = round(limit_s / robot.control_dt)
    render = policy.uses_images or (record_to is not None and bool(robot.cameras))
    policy.reset()
    writer = None
    steps, termination, obs, path, success = 0, TIME_LIMIT, None, None, False
    try:
        obs = robot.reset(config)
        if render:
            obs = robot.observe(render=True)
    except (ArmFault, TimeoutError) as exc:  # the drivers are gone: nothing runs
        obs, termination = None, FAULT + str(robot.fault or exc)
    try:
        if obs is not None:
            writer = None if record_to is None else EpisodeRecording(record_to, robot, config, seed, attrs)
            steps, termination, obs = _drive(robot, policy, obs, writer, render, limit_s, max_steps, stop_requested)
        success = label(termination) if steps > 0 else False
        if writer is not None and writer.frame_count > 0:
            path = writer.finalize({"success": success, "termination": termination, "judged_by": "operator"})
            writer = None
    finally:
        if writer is not None:
            writer.abort()
    return RobotEpisode(
        index=index,
        config=config,
        seed=seed,
        success=success,
        termination=termination,
        steps=steps,
        time_s=0.0 if obs is None else float(obs.time_s),
        wall_time_s=time.perf_counter() - started,
        path=path,
    )


def _drive(
    robot: Robot,
    policy: Policy,
    obs: Observation,
    writer: EpisodeRecording | None,
    render: bool,
    limit_s: float,
    max_steps: int,
    stop_requested: Callable[[], bool],
) -> tuple[int, str, Observation]:
    """The policy's steps: (steps applied, termination, the last observation)."""
    steps = 0
    while steps < max_steps and obs.time_s < limit_s - 1e-9:
        if stop_requested():
            return steps, STOPPED, obs
        try:
            if robot.fault is not None:
                raise ArmFault(robot.fault)
            action = policy.select_action(obs)
            robot.apply_action(action)
            steps += 1
            if writer is not None:
                writer.append(obs, robot.X_WE_cmd, robot.width_cmd, _keypoints(policy))
            robot.advance()
            obs = robot.observe(render=render)
        except (ArmFault, TimeoutError) as exc:  # TimeoutError: no status at all (a driver gone)
            return steps, FAULT + str(robot.fault or exc), obs
        except KeyboardInterrupt:  # Ctrl-C that reached the loop itself (no handler turned it into a stop)
            return steps, STOPPED, obs
    return steps, TIME_LIMIT, obs


def _keypoints(policy: Policy) -> dict[str, Any]:
    points = policy.last_keypoints
    return {} if points is None else {KEYPOINTS_KEY: np.asarray(points, np.float32)}


def recording_attrs(robot: Robot, policy_name: str, policy: Policy) -> dict[str, Any]:
    """What a robot rollout's recording says of itself: a simulated rollout's attributes, and which robot."""
    return {
        "source": "rollout",
        "robot": "sim" if robot.simulated else "lcm",
        "policy": policy_name,
        KEYPOINT_CAMERAS_ATTR: [c.name for c in policy_cameras(policy)],
    }
