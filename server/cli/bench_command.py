"""`vmc bench NAME`: a benchmark, printed as one JSON object (and kept for the dashboard's Benchmarks page)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from server.cli.common import add_verb, check_device, open_db, settings_from

NETWORK_BENCHES = ("descriptors", "ddp", "policy")  # the ones that train and run networks, on --device


def cmd_bench(args: argparse.Namespace) -> int:
    from server.bench import run_bench

    if args.name in NETWORK_BENCHES:
        check_device(args.device, settings_from(args))
    if args.name == "teleop":
        from server.bench.teleop import bench_teleop

        result = bench_teleop(task=args.task or "push_box", steps=args.teleop_steps)
    else:
        result = run_bench(args.name, settings_from(args), args)
    if args.store:
        from server.bench.machine import source_commit
        from server.services import bench_runs

        with open_db(settings_from(args)).write() as session:
            bench_runs.record(session, args.name, result, source_commit())
    print(json.dumps(result))
    return 0


def register(sub: Any) -> None:
    p = add_verb(sub, "bench", cmd_bench, "run a benchmark; prints a JSON object on its last line")
    p.add_argument(
        "name", choices=["queue", "sim", "descriptors", "ddp", "policy", "teleop", "robot"], help="benchmark name"
    )
    p.add_argument("--jobs", type=int, default=500, help="jobs per run (queue)")
    p.add_argument("--task", default="push_box", help="task to simulate (sim, teleop)")
    p.add_argument("--episodes", type=int, default=2, help="expert episodes per mode (sim)")
    p.add_argument("--steps", type=int, default=10, help="training steps of each kind (descriptors), timed steps (ddp)")
    p.add_argument("--policy-steps", type=int, default=200, help="dd_2d training steps (policy)")
    p.add_argument("--resnet-steps", type=int, default=10, help="e2e_resnet34 training steps (policy)")
    p.add_argument("--control-steps", type=int, default=50, help="closed-loop steps timed (policy)")
    p.add_argument(
        "--device",
        help="where the networks run (descriptors, ddp, policy): auto, cpu, cuda or cuda:N (default: VMC_DEVICE)",
    )
    p.add_argument("--teleop-steps", type=int, default=60, help="loop steps timed per resolution (teleop)")
    p.add_argument("--robot-seconds", type=float, default=3.0, help="seconds per status and latency phase (robot)")
    p.add_argument("--loop-steps", type=int, default=50, help="control steps of the station over LCM timed (robot)")
    p.add_argument(
        "--sim-driver",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="start a simulated driver for the run (robot; default: the drivers on VMC_LCM_URL, the arm moves)",
    )
    p.add_argument("--lcm-url", help="LCM URL (VMC_LCM_URL; robot)")
    p.add_argument(
        "--store",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="keep the figures in the database for the dashboard's Benchmarks page",
    )
