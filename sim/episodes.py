"""Run one episode: reset to a configuration, let a controller act at the control rate under the task's
disturbances, optionally record every step into the episode store, and judge the outcome."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sim.disturbances import Disturber, Push
from sim.episode_store import EpisodeWriter
from sim.experts import Controller
from sim.objects import object_dimensions
from sim.recorder import camera_attrs, step_frame
from sim.simulation import StationSim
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


def run_episode(
    sim: StationSim,
    config: ObjectConfig,
    controller: Controller,
    *,
    seed: int,
    record_to: Path | None = None,
    attrs: dict[str, Any] | None = None,
    stop_when_done: bool = True,
) -> EpisodeResult:
    """Roll out `controller` from `config`; with `record_to`, write every step as an episode."""
    task = sim.scenario.task
    started = time.perf_counter()
    disturber = Disturber(task.disturbances, seed)
    controller.reset()
    render = record_to is not None and bool(sim.cameras)
    obs = sim.reset(config)
    dt = sim.control_dt
    steps_max = round(task.time_limit_s / dt)
    quiet_after = task.disturbances.active_until_fraction * task.time_limit_s
    writer = None
    if record_to is not None:
        meta = {
            "task": task.kind,
            "object_config": config.as_dict(),
            "seed": seed,
            "control_rate_hz": sim.scenario.controller.control_rate_hz,
            **camera_attrs(sim.cameras, sim.station.label_object, sim.station.label_robot),
            **(attrs or {}),
        }
        writer = EpisodeWriter.create(record_to, meta)
    termination = "time_limit"
    steps = 0
    try:
        # Pipelined: the images of step k render (in the render processes, if any) while step k-1 is written
        # and step k's physics runs; the main process only waits when rendering is the slower of the two.
        if render:
            sim.begin_render()
        for step in range(1, steps_max + 1):
            steps = step
            action = controller.select_action(obs)
            sim.apply_action(action)
            X_WE_cmd, width_cmd = sim.X_WE_cmd, sim.width_cmd
            quiet = obs.time_s >= quiet_after or controller.done  # no pushes after the task is done
            push = None if quiet else disturber.maybe_push(obs.time_s, dt)
            if push is not None:
                sim.set_object_wrench(push.wrench_W())
                sim.advance(push.duration_s)
                sim.set_object_wrench(np.zeros(6))
                if dt - push.duration_s > 1e-9:
                    sim.advance(dt - push.duration_s)
            else:
                sim.advance()
            finished = (stop_when_done and controller.done) or step == steps_max
            if render:
                obs.cameras = sim.end_render()
            next_obs = sim.observe(render=False)
            if render and not finished:
                sim.begin_render()
            if writer is not None:
                writer.append(step_frame(obs, X_WE_cmd, width_cmd, sim.cameras, task.object))
            obs = next_obs
            if stop_when_done and controller.done:
                termination = "expert_done"
                break
        outcome = judge(task, sim.scenario.object_nominal_W, obs.X_WE, obs.X_WO, object_dimensions(task.object)[2])
        path = None
        if writer is not None:
            path = writer.finalize(
                {
                    "success": outcome.success,
                    "termination": termination,
                    "translation_error_m": outcome.translation_error_m,
                    "rotation_error_deg": outcome.rotation_error_deg,
                    "pushes": [{"start_s": p.start_s, "force_W": p.force_W.tolist()} for p in disturber.pushes],
                }
            )
            writer = None
    finally:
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
