"""Closed-loop rollouts of a trained policy in Drake: one per test configuration, judged by the task's criterion.

The station renders only the policy's camera(s), at the resolution the policy was trained on, without label
images (ground truth no policy sees), each camera in its own process (sim/render_pool.py): physics then runs
without a renderer to keep up to date at every physics step, and two cameras render side by side. A rollout can
be recorded as an episode (the policy's keypoints included, under `policy/keypoints`) for replay.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ml.policies.runtime import Policy, Precision, load_policy
from sim.episode_writer import remove_leftovers
from sim.episodes import run_episode
from sim.scenario import Scenario, scenario_for_task
from sim.simulation import StationSim
from sim.task_runtime import ObjectConfig

if TYPE_CHECKING:
    import torch

KEYPOINTS_KEY = "policy/keypoints"
KEYPOINT_CAMERAS_ATTR = "keypoint_cameras"  # the cameras the 2D keypoints belong to, in order, equal shares


@dataclass
class RolloutRecord:
    """The outcome of one rollout."""

    index: int
    config: ObjectConfig
    seed: int
    success: bool
    score: float
    translation_error_m: float
    rotation_error_deg: float
    termination: str
    steps: int
    sim_time_s: float
    wall_time_s: float
    path: Path | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "x": self.config.x,
            "y": self.config.y,
            "yaw_deg": self.config.yaw_deg,
            "seed": self.seed,
            "success": self.success,
            "score": self.score,
            "translation_error_m": self.translation_error_m,
            "rotation_error_deg": self.rotation_error_deg,
            "termination": self.termination,
            "steps": self.steps,
            "sim_time_s": self.sim_time_s,
            "wall_time_s": self.wall_time_s,
            "path": None if self.path is None else str(self.path),
        }


def rollout_scenario(policy: Policy, task: str, disturbances: bool | None = None) -> Scenario:
    """The task's scenario with only the policy's camera(s), at the policy's resolution, without label images."""
    cam = policy.model.camera
    scenario = scenario_for_task(task, render=policy.uses_images, render_labels=False)
    if policy.uses_images:
        scenario = scenario.with_resolution(cam.width, cam.height)
        names = [cam.name] + ([policy.model.second_camera.name] if policy.model.second_camera is not None else [])
        cameras = [c for name in names for c in scenario.cameras if c.name == name]  # in the policy's order
        if len(cameras) < len(names):
            raise ValueError(f"the task's scenario lacks a camera of {names} for this policy")
        scenario = scenario.model_copy(update={"cameras": cameras})
    else:
        scenario = scenario.model_copy(update={"cameras": []})
    if disturbances is not None:
        pushes = scenario.task.disturbances.model_copy(update={"enabled": disturbances})
        scenario = scenario.model_copy(update={"task": scenario.task.model_copy(update={"disturbances": pushes})})
    return scenario


def rollout_sim(scenario: Scenario) -> StationSim:
    """The station a policy runs in: cameras, if any, render in their own processes."""
    return StationSim(scenario, parallel_render=True)


def run_rollouts(
    policy_path: Path,
    task: str,
    configs: Sequence[tuple[int, ObjectConfig, int]],
    record_path: Callable[[int], Path] | None = None,
    disturbances: bool | None = None,
    on_rollout: Callable[[RolloutRecord], None] | None = None,
    precision: Precision = "float32",
    device: str | torch.device = "cpu",
    between_steps: Callable[[], None] | None = None,
) -> list[RolloutRecord]:
    """Roll the policy out from each (index, configuration, seed); record rollout i as an episode at
    `record_path(i)` (the caller owns where episodes live). `between_steps` may raise to stop mid-rollout
    (`run_episode`): the rollouts finished before it have been handed to `on_rollout`.
    `precision` is how a frozen descriptor network runs, `device` where the policy's networks do
    (`ml.policies.runtime.load_policy`)."""
    policy = load_policy(policy_path, device, precision)
    scenario = rollout_scenario(policy, task, disturbances)
    keypoint_cameras = [c.name for c in scenario.cameras]  # the policy's camera, then its second camera
    sim = rollout_sim(scenario)
    records = []
    try:
        for index, config, seed in configs:
            path = None if record_path is None else record_path(index)
            if path is not None:
                remove_leftovers(path)  # a shard killed mid-rollout left it; the rollout is redone from its seed

            def extras() -> dict[str, Any]:
                points = policy.last_keypoints
                return {} if points is None else {KEYPOINTS_KEY: np.asarray(points, np.float32)}

            started = time.perf_counter()
            result = run_episode(
                sim,
                config,
                policy,
                seed=seed,
                record_to=path,
                # The file's name only: an episode is shown to viewers, the folders of the server are not.
                attrs={"source": "rollout", "policy": policy_path.name, KEYPOINT_CAMERAS_ATTR: keypoint_cameras},
                stop_when_done=False,
                frame_extras=extras if path is not None else None,
                between_steps=between_steps,
            )
            record = RolloutRecord(
                index=index,
                config=config,
                seed=seed,
                success=bool(result.outcome.success),
                score=float(result.outcome.score),
                translation_error_m=float(result.outcome.translation_error_m),
                rotation_error_deg=float(result.outcome.rotation_error_deg),
                termination=result.termination,
                steps=result.steps,
                sim_time_s=result.sim_time_s,
                wall_time_s=time.perf_counter() - started,
                path=result.path,
            )
            records.append(record)
            if on_rollout is not None:
                on_rollout(record)
    finally:
        sim.close()
    return records
