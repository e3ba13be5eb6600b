"""The `vmc` argument parser, assembled from each group's `register`."""

from __future__ import annotations

import argparse

from server.cli import (
    app_commands,
    bench_command,
    calibrate_commands,
    demos_commands,
    experiment_commands,
    job_commands,
    robot_commands,
    train_commands,
)

GROUPS = (
    app_commands,
    job_commands,
    demos_commands,
    train_commands,
    experiment_commands,
    robot_commands,
    calibrate_commands,
    bench_command,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vmc", description="Visuomotor Correspondence: app, workers and tools.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in GROUPS:
        group.register(sub)
    return parser
