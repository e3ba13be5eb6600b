"""Simulation speed: real-time factor without cameras and while recording both cameras, seconds per episode.

Each mode runs the task's scripted expert on the same train configurations; "record" modes write every step
(both cameras' RGB, depth and labels at 10 Hz) to a temporary episode store, as `generate_demos` does.
"""

from __future__ import annotations

import platform
import tempfile
import time
from pathlib import Path
from typing import Any

from sim.episodes import run_episode
from sim.experts import expert_for
from sim.scenario import CPU_RESOLUTION, scenario_for_task
from sim.simulation import StationSim
from sim.task_runtime import configurations


def _mode(
    task: str, episodes: int, resolution: tuple[int, int] | None, record: bool, parallel: bool = False
) -> dict[str, Any]:
    scenario = scenario_for_task(task, render=resolution is not None)
    if resolution is not None:
        scenario = scenario.with_resolution(*resolution)
    t0 = time.perf_counter()
    sim = StationSim(scenario, parallel_render=parallel)
    build_s = time.perf_counter() - t0
    expert = expert_for(scenario.task, scenario.object_nominal_W)
    sim_s = wall_s = 0.0
    steps = successes = 0
    with tempfile.TemporaryDirectory(prefix="vmc-bench-sim-") as tmp:
        for i, config in enumerate(configurations(scenario.task, "train", 0, episodes)):
            path = Path(tmp) / f"ep_{i}.zarr" if record else None
            result = run_episode(sim, config, expert, seed=i, record_to=path)
            sim_s += result.sim_time_s
            wall_s += result.wall_time_s
            steps += result.steps
            successes += result.outcome.success
    slots = sim.render_slots
    sim.close()
    return {
        "cameras": "none" if resolution is None else f"2 x {resolution[0]}x{resolution[1]}",
        "recording": record,
        "render_processes": len(scenario.cameras) if parallel and resolution is not None else 0,
        "renders_in_flight_max": slots if parallel and resolution is not None else 0,
        "episodes": episodes,
        "expert_successes": successes,
        "sim_seconds": round(sim_s, 2),
        "wall_seconds": round(wall_s, 2),
        "real_time_factor": round(sim_s / wall_s, 3),
        "seconds_per_episode": round(wall_s / episodes, 2),
        "ms_per_control_step": round(1000 * wall_s / max(steps, 1), 1),
        "build_seconds": round(build_s, 2),
    }


def bench_sim(task: str = "push_box", episodes: int = 2) -> dict[str, Any]:
    """Real-time factors of the station for `task`: no cameras, recording at 640x480 and at the CPU preset's size."""
    from server.bench.machine import reference_ms

    reference_start = reference_ms()
    modes = [
        _mode(task, episodes, None, record=False),
        _mode(task, episodes, (640, 480), record=True),
        _mode(task, episodes, (640, 480), record=True, parallel=True),
        _mode(task, episodes, CPU_RESOLUTION, record=True),
        _mode(task, episodes, CPU_RESOLUTION, record=True, parallel=True),
    ]
    return {
        "bench": "sim",
        "command": f"vmc bench sim --task {task} --episodes {episodes}",
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "machine_reference_ms": {"start": reference_start, "end": reference_ms()},
        "task": task,
        "control_rate_hz": 10.0,
        "modes": modes,
        "recording_640x480_real_time_factor": {
            "in_process": modes[1]["real_time_factor"],
            "render_processes": modes[2]["real_time_factor"],
        },
        "target_1x_met": max(modes[1]["real_time_factor"], modes[2]["real_time_factor"]) >= 1.0,
    }
