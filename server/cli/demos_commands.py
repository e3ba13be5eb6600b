"""`vmc demos generate | check-expert`: expert demonstrations, and the expert measured as a policy is."""

from __future__ import annotations

import argparse
import json
from typing import Any

from server.cli.common import add_group, add_verb, config_from, open_db, run_verb_jobs, settings_from


def cmd_demos_generate(args: argparse.Namespace) -> int:
    """A `generate_demos` job run here (a killed run is taken up again by any `vmc worker` once its lease ends)."""
    from server.cli_flags import DEMOS_FLAGS
    from server.jobs.preflight import check_generate_demos
    from server.schemas.job_configs import GenerateDemosConfig
    from server.services.demos import task_row

    settings = settings_from(args)
    db = open_db(settings)
    config = GenerateDemosConfig.model_validate(config_from(args, DEMOS_FLAGS))
    check_generate_demos(config, task_row(db, config.task)[1], settings.data_dir)  # refused before it is queued
    return run_verb_jobs(settings, db, "generate_demos", [config.model_dump(mode="json")])


def cmd_demos_check_expert(args: argparse.Namespace) -> int:
    """Print the expert's success on the test configurations, run as `vmc eval` runs a policy, as JSON."""
    from server.schemas.job_configs import EvaluateConfig, GenerateDemosConfig
    from server.services.demos import check_expert

    settings = settings_from(args)
    task = args.task or GenerateDemosConfig().task
    rollouts = EvaluateConfig().rollouts if args.rollouts is None else args.rollouts
    seed = EvaluateConfig().seed if args.seed is None else args.seed
    print(json.dumps(check_expert(open_db(settings), task, rollouts, seed, args.disturbances)))
    return 0


def register(sub: Any) -> None:
    from server.cli_flags import DEMOS_FLAGS, add_model_flags
    from server.schemas.job_configs import EvaluateConfig, GenerateDemosConfig

    group = add_group(sub, "demos", "scripted-expert demonstrations")
    p = add_verb(group, "generate", cmd_demos_generate, "record expert demonstrations (episode i from seed + i)")
    add_model_flags(p, GenerateDemosConfig, DEMOS_FLAGS, {"resolution": ("WIDTH", "HEIGHT")})
    check_help = (
        "run the expert as a policy is evaluated (test configurations, never stopped, pushed throughout); "
        "reports its success and its setpoint gain (how sharply it answers the state: sim/expert_gains.py)"
    )
    p = add_verb(group, "check-expert", cmd_demos_check_expert, check_help)
    add_model_flags(p, GenerateDemosConfig, {"task": None})
    add_model_flags(p, EvaluateConfig, {"rollouts": None, "seed": None, "disturbances": None})
