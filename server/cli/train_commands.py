"""`vmc train descriptors | policy | ensemble` and `vmc eval`: training and evaluation jobs run here."""

from __future__ import annotations

import argparse
import json
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from server.cli.common import (
    add_config_flags,
    add_group,
    add_verb,
    check_device,
    config_from,
    open_db,
    run_and_print,
    run_jobs,
    run_verb_jobs,
    settings_from,
    submit,
)


def cmd_train_descriptors(args: argparse.Namespace) -> int:
    """A train_descriptors job run here; with `--node-rank R` > 0, this machine's ranks of another's job."""
    from server.cli_flags import DESCRIPTOR_FLAGS

    settings = settings_from(args)
    config = config_from(args, DESCRIPTOR_FLAGS)
    if args.node_rank:
        from ml.descriptors.distributed import join_descriptor_training

        return join_run_here(args, settings, config, join_descriptor_training)
    check_device(config.get("device"), settings)
    return run_verb_jobs(settings, open_db(settings), "train_descriptors", [config])


def join_run_here(
    args: argparse.Namespace, settings: Any, config: dict[str, Any], join: Callable[[Any, Path, Path], None]
) -> int:
    """Run this machine's ranks of a training whose job runs on node 0 (at --master-addr): rank 0 sends the plan,
    so only the launch flags count here. Prints a JSON line when the run ends."""
    from ml.distributed_run import RankFailedError
    from ml.launch import Launch
    from server.cli_flags import LAUNCH_FLAGS

    launch = Launch(
        nproc_per_node=int(config.get("nproc_per_node", 1)),
        nnodes=int(config.get("nnodes", 1)),
        node_rank=int(args.node_rank),
        master_addr=config.get("master_addr"),
        master_port=int(config.get("master_port", 29500)),
    )
    if not 0 < launch.node_rank < launch.nnodes:
        raise SystemExit(
            f"--node-rank {launch.node_rank} must lie in 1..{launch.nnodes - 1} (--nnodes {launch.nnodes})"
        )
    if launch.master_addr is None:
        raise SystemExit("--node-rank needs --master-addr: the address of node 0, where the job runs")
    ignored = sorted(k for k in config if k not in LAUNCH_FLAGS)
    if ignored:
        print(f"joining a run: rank 0 sends its config, so {', '.join(ignored)} given here are not used", flush=True)
    folder = Path(tempfile.mkdtemp(prefix=f"vmc-node-{launch.node_rank}-"))  # this machine's, not the shared folder
    outcome: dict[str, Any] = {"node_rank": launch.node_rank, "nnodes": launch.nnodes, "log": str(folder)}
    try:
        join(launch, settings.data_dir, folder)
    except RankFailedError as exc:
        print(json.dumps({**outcome, "status": "failed", "error": str(exc)}))
        return 1
    print(json.dumps({**outcome, "status": "succeeded"}))
    return 0


def policy_config(args: argparse.Namespace) -> dict[str, Any]:
    from server.cli_flags import POLICY_FLAGS

    config = config_from(args, POLICY_FLAGS)
    if args.no_noise:
        config["noise"] = {**config.get("noise", {}), "enabled": False}
    return config


def cmd_train_policy(args: argparse.Namespace) -> int:
    """One policy; with `--ensemble K` > 1, K policies (seeds seed .. seed + K - 1) and the ensemble of them."""
    if args.ensemble < 1:
        raise SystemExit("--ensemble must be at least 1")
    settings = settings_from(args)
    config = policy_config(args)
    if args.node_rank:
        from ml.policies.distributed import join_policy_training

        return join_run_here(args, settings, config, join_policy_training)
    check_device(config.get("device"), settings)
    db = open_db(settings)
    if args.ensemble == 1:
        return run_verb_jobs(settings, db, "train_policy", [config])
    seed = int(config.get("seed", 0))
    ids = [submit(db, "train_policy", {**config, "seed": seed + i}) for i in range(args.ensemble)]
    device = {"device": config["device"]} if config.get("device") else {}
    ids.append(submit(db, "ensemble_policy", {"policy_job_ids": ids, **device}, ids))
    return run_and_print(settings, db, ids, max(0, min(args.ensemble, settings.workers) - 1))


def cmd_train_ensemble(args: argparse.Namespace) -> int:
    """The ensemble of trained (or still training) policies: waits for them, then combines them."""
    from server.cli_flags import DEVICE_FLAGS, model_args

    try:
        ids = [int(v) for v in args.policy_jobs.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"--policy-jobs takes comma-separated job ids, got {args.policy_jobs!r}") from None
    settings = settings_from(args)
    config = {"policy_job_ids": ids, **model_args(args, DEVICE_FLAGS)}
    check_device(config.get("device"), settings)
    db = open_db(settings)
    return run_and_print(settings, db, [submit(db, "ensemble_policy", config, ids)])


def cmd_eval(args: argparse.Namespace) -> int:
    from server.cli_flags import EVAL_FLAGS

    if args.robot == "lcm":  # the real arm: in this process, with an operator (server/cli/robot_eval.py)
        from server.cli.robot_eval import cmd_robot_eval

        return cmd_robot_eval(args)
    if args.episodes is not None or args.lcm_url is not None:
        raise SystemExit("--episodes and --lcm-url go with --robot lcm; the simulation takes --rollouts")
    settings = settings_from(args)
    config = config_from(args, EVAL_FLAGS)
    check_device(config.get("device"), settings)
    db = open_db(settings)
    config["shards"] = shards = int(config.get("shards") or max(1, settings.workers))
    # Waits for a policy job still training; a failed or cancelled one is refused before anything is queued.
    parents = [int(config["policy_job_id"])] if config.get("policy_job_id") is not None else []
    job_id = submit(db, "evaluate", config, parents)
    ran = run_jobs(settings, db, [job_id], shards - 1)
    summaries = [j for j in ran.values() if j.kind == "summarize_evaluation"]
    summary = dict(summaries[-1].result) if summaries and summaries[-1].result is not None else None
    failed = [f"job {j.id} ({j.kind}): {j.error or j.status}" for j in ran.values() if j.status != "succeeded"]
    print(json.dumps({"job": job_id, "summary": summary, "failed": failed}, default=str))
    return 0 if summary is not None and not failed else 1


def register(sub: Any) -> None:
    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.policies.config import PolicyTrainingConfig
    from server.cli.robot_eval import add_robot_flags
    from server.cli_flags import DESCRIPTOR_FLAGS, DEVICE_FLAGS, EVAL_FLAGS, POLICY_FLAGS, add_model_flags
    from server.schemas.job_configs import EvaluateConfig

    group = add_group(sub, "train", "train models here, as jobs")
    p = add_verb(group, "descriptors", cmd_train_descriptors, "train dense descriptors on recorded demonstrations")
    add_model_flags(p, DescriptorTrainingConfig, DESCRIPTOR_FLAGS)
    node_help = (
        "this machine's place in a run over --nnodes machines: 0 (default) runs the job here, R > 0 joins the run "
        "whose job runs at --master-addr with this machine's --nproc-per-node processes"
    )
    p.add_argument("--node-rank", type=int, default=0, metavar="R", help=node_help)
    add_config_flags(p)

    p = add_verb(group, "policy", cmd_train_policy, "train a visuomotor policy on recorded demonstrations")
    add_model_flags(p, PolicyTrainingConfig, POLICY_FLAGS)
    p.add_argument("--no-noise", action="store_true", help="switch noise augmentation off")
    p.add_argument("--node-rank", type=int, default=0, metavar="R", help=node_help)
    ensemble_help = "train K policies (seeds seed..seed+K-1) and their ensemble"
    p.add_argument("--ensemble", type=int, default=1, metavar="K", help=ensemble_help)
    add_config_flags(p)

    p = add_verb(group, "ensemble", cmd_train_ensemble, "average the actions of trained policies (one policy)")
    p.add_argument("--policy-jobs", required=True, help="comma-separated train_policy job ids (2 or more)")
    add_model_flags(p, PolicyTrainingConfig, DEVICE_FLAGS)  # the ensemble config's field is the same

    p = add_verb(sub, "eval", cmd_eval, "roll a trained policy out on the task's test configurations")
    add_model_flags(p, EvaluateConfig, EVAL_FLAGS)
    add_robot_flags(p)
