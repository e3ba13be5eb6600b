"""`vmc bench <name>`: benchmarks that print one JSON object (figures, never test assertions)."""

from __future__ import annotations

import argparse
from typing import Any

from server.settings import Settings


def run_bench(name: str, settings: Settings, args: argparse.Namespace) -> dict[str, Any]:
    """Run the benchmark called `name` and return its figures."""
    if name == "queue":
        from server.bench.queue import bench_queue

        return bench_queue(settings, jobs=args.jobs)
    if name == "sim":
        from server.bench.sim import bench_sim

        return bench_sim(task=args.task, episodes=args.episodes)
    if name == "descriptors":
        from server.bench.descriptors import bench_descriptors

        return bench_descriptors(steps=args.steps, device=args.device or settings.device)
    if name == "ddp":
        from server.bench.ddp import bench_ddp

        return bench_ddp(steps=args.steps, device=args.device or settings.device)
    if name == "policy":
        from server.bench.policy import bench_policy

        return bench_policy(
            steps=args.policy_steps,
            resnet_steps=args.resnet_steps,
            control_steps=args.control_steps,
            device=args.device or settings.device,
        )
    if name == "robot":
        from server.bench.robot import bench_robot

        return bench_robot(settings, seconds=args.robot_seconds, loop_steps=args.loop_steps, sim_driver=args.sim_driver)
    raise ValueError(f"unknown benchmark {name!r}")
