"""Run one episode: reset to a configuration, let a controller act at the control rate under the task's
disturbances, optionally record every step into the episode store, and judge the outcome."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydrake.math import RigidTransform

from sim.commands import ExecutionNoise
from sim.disturbances import Disturber, Push
from sim.experts import Controller
from sim.objects import object_dimensions
from sim.recorder import EpisodeRecording
from sim.simulation import Observation, StationSim
from sim.task_runtime import ObjectConfig, Outcome, judge


@dataclass
class EpisodeResult:
    """What happened in one episode."""

    config: ObjectConfig
    seed: int
    outcome: Outcome
    steps: int
    sim_time_s: float
    wall_time_s: float
    pushes: list[Push] = field(default_factory=list)
    termination: str = "time_limit"
    path: Path | None = None


class _Frames:
    """Frames on their way to the recording, waiting for their images.

    A controller that acts on images gets them before it acts; one that does not lets rendering run up to
    `render_slots - 1` steps behind physics, so the render processes, the physics and the writing of earlier
    frames all run at once.
    """

    def __init__(self, sim: StationSim, writer: EpisodeRecording | None, render: bool, uses_images: bool) -> None:
        self.sim, self.writer, self.render, self.uses_images = sim, writer, render, uses_images
        self.lag = 0 if uses_images else sim.render_slots - 1
        self.waiting: deque[tuple[Observation, RigidTransform, float, dict[str, Any]]] = deque()

    def begin(self, obs: Observation) -> None:
        """Start rendering `obs`'s step; a controller that acts on images has them in `obs` when this returns."""
        if self.render:
            self.sim.begin_render()
            if self.uses_images:
                obs.cameras = self.sim.end_render()

    def add(self, obs: Observation, extras: dict[str, Any]) -> None:
        self.waiting.append((obs, self.sim.X_WE_cmd, self.sim.width_cmd, extras))

    def write_ready(self, keep: int | None = None) -> None:
        """Write every frame but the newest `keep` (default: as many as rendering may lag)."""
        while len(self.waiting) > (self.lag if keep is None else keep):
            done_obs, X_cmd, width, extras = self.waiting.popleft()
            if self.render and not self.uses_images:
                done_obs.cameras = self.sim.end_render()
            if self.writer is not None:
                self.writer.append(done_obs, X_cmd, width, extras)


def _advance(sim: StationSim, push: Push | None) -> None:
    """One control step of physics, with `push`'s wrench on the object for its duration."""
    if push is None:
        sim.advance()
        return
    sim.set_object_wrench(push.wrench_W())
    sim.advance(push.duration_s)
    sim.set_object_wrench(np.zeros(6))
    if sim.control_dt - push.duration_s > 1e-9:
        sim.advance(sim.control_dt - push.duration_s)


def run_episode(
    sim: StationSim,
    config: ObjectConfig,
    controller: Controller,
    *,
    seed: int,
    record_to: Path | None = None,
    attrs: dict[str, Any] | None = None,
    stop_when_done: bool = True,
    frame_extras: Callable[[], dict[str, Any]] | None = None,
    hold_after_done_s: float = 0.0,
    execution_noise: ExecutionNoise | None = None,
    between_steps: Callable[[], None] | None = None,
) -> EpisodeResult:
    """Roll out `controller` from `config`; with `record_to`, write every step as an episode (removed again if the
    episode raises: `between_steps`, called before each step, may raise to abandon it when a job must stop).

    `frame_extras`, called right after each action is chosen, adds keys to that step's frame (a policy's
    keypoints, say). With `stop_when_done`, the episode goes on for `hold_after_done_s` after the controller is
    done, so that a demonstration also shows holding still at the goal (within the time limit).

    With `execution_noise`, each step executes the controller's setpoint plus noise while the frame records the
    controller's own (DART-style demonstrations; the noise's generator is seeded from `seed`).

    Pushes stop once a demonstration's controller is done (it is about to stop). An episode run to the time
    limit (`stop_when_done=False`: a policy's evaluation, or the expert run as one) is pushed through the whole
    disturbance window whatever the controller says, as a policy is.
    """
    task = sim.scenario.task
    started = time.perf_counter()
    disturber = Disturber(task.disturbances, seed)
    noise_rng = np.random.default_rng([seed, 0x0D])  # apart from the pushes' stream
    controller.reset()
    render = bool(sim.cameras) and (record_to is not None or controller.uses_images)
    obs = sim.reset(config)
    dt = sim.control_dt
    quiet_after = task.disturbances.active_until_fraction * task.time_limit_s
    writer = None if record_to is None else EpisodeRecording(record_to, sim, config, seed, attrs)
    frames = _Frames(sim, writer, render, controller.uses_images)
    termination = "time_limit"
    steps = 0
    hold_steps = round(hold_after_done_s / dt)
    done_steps = 0
    try:
        for step in range(1, round(task.time_limit_s / dt) + 1):
            if between_steps is not None:
                between_steps()
            steps = step
            frames.begin(obs)
            sim.apply_action(controller.select_action(obs))
            frames.add(obs, frame_extras() if frame_extras is not None else {})
            if execution_noise is not None and execution_noise.enabled:
                sim.command_setpoint(execution_noise.perturb(sim.X_WE_cmd, noise_rng), sim.width_cmd)
            quiet = obs.time_s >= quiet_after or (stop_when_done and controller.done)
            _advance(sim, None if quiet else disturber.maybe_push(obs.time_s, dt))
            frames.write_ready()
            obs = sim.observe(render=False)
            done_steps = done_steps + 1 if controller.done else 0
            if stop_when_done and controller.done and done_steps > hold_steps:
                termination = "expert_done"
                break
        frames.write_ready(keep=0)
        outcome, path = _judged(sim, obs, writer, termination, disturber)
        writer = None  # finalized
    finally:
        sim.discard_renders()  # none in flight after an error either
        if writer is not None:
            writer.abort()
    return EpisodeResult(
        config=config,
        seed=seed,
        outcome=outcome,
        steps=steps,
        sim_time_s=float(obs.time_s),
        wall_time_s=time.perf_counter() - started,
        pushes=list(disturber.pushes),
        termination=termination,
        path=path,
    )


def _judged(
    sim: StationSim, obs: Observation, writer: EpisodeRecording | None, termination: str, disturber: Disturber
) -> tuple[Outcome, Path | None]:
    """The episode's outcome, and its recording (if any) finalized with how it ended."""
    task = sim.scenario.task
    height = object_dimensions(task.object)[2]
    outcome = judge(task, sim.scenario.object_nominal_W, obs.X_WE, obs.object_pose(), height)
    path = None if writer is None else writer.finalize(_summary(outcome, termination, disturber))
    return outcome, path


def _summary(outcome: Outcome, termination: str, disturber: Disturber) -> dict[str, Any]:
    """What a recorded episode's attributes say of how it ended."""
    return {
        "success": outcome.success,
        "termination": termination,
        "translation_error_m": outcome.translation_error_m,
        "rotation_error_deg": outcome.rotation_error_deg,
        "pushes": [{"start_s": p.start_s, "force_W": p.force_W.tolist()} for p in disturber.pushes],
    }
