"""`vmc experiment compare | table1`: method comparisons as dependent jobs, then their tables."""

from __future__ import annotations

import argparse
import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from server.cli.common import add_group, add_verb, open_db, parse_set, run_jobs, settings_from, submit
from server.services.experiment_runs import PlannedCell

DEFAULT_METHODS = ("gt_2d", "dd_2d", "e2e", "ae")


def _methods(args: argparse.Namespace) -> list[dict[str, Any]]:
    """`--methods gt_2d,dd_2d:second_camera=right` -> one policy config per method; `:key=value` sets any
    train_policy field of that method (as `--set` does)."""
    from ml.policies.representation_configs import KINDS
    from server.errors import InvalidInputError

    names = [m.strip() for m in (args.methods or ",".join(DEFAULT_METHODS)).split(",") if m.strip()]
    variants = []
    for name in names:
        representation, *overrides = name.split(":")
        if representation not in KINDS:
            raise InvalidInputError(
                "--methods", f"unknown representation {representation!r}; choose from {','.join(KINDS)}"
            )
        variant = {**parse_set(overrides), "representation": representation}
        variants.append(variant)
        if args.ablation == "noise":
            variants.append({**variant, "noise": {**variant.get("noise", {}), "enabled": False}})
    return variants


def _shared_jobs(db: Any, args: argparse.Namespace, variants: list[dict[str, Any]]) -> tuple[int, int | None]:
    """The demonstrations and descriptor jobs of a comparison: the given ones, or queued here."""
    from server.services.experiment_table import needs_descriptors
    from sim.scenario import POLICY_RESOLUTION

    demos_job = args.demos_job
    if demos_job is None:
        demos_cfg: dict[str, Any] = {"task": args.task, "episodes": args.demos, "split": "train", "seed": args.seed}
        if args.preset == "cpu":
            demos_cfg["resolution"] = list(POLICY_RESOLUTION)  # the cpu presets' image size
        demos_job = submit(db, "generate_demos", demos_cfg)
    descriptor_job = args.descriptor_job
    if descriptor_job is None and any(needs_descriptors(v["representation"]) for v in variants):
        descriptor_cfg = {"task": args.task, "preset": args.preset, "demos_job_id": demos_job}
        descriptor_job = submit(db, "train_descriptors", descriptor_cfg, [demos_job])
    return demos_job, descriptor_job


def cmd_experiment_compare(args: argparse.Namespace) -> int:
    """Demonstrations -> descriptors -> one policy per method -> evaluations, as dependent jobs; then the table."""
    from server.services.comparisons import compare_table, store_table
    from server.services.experiment_table import needs_descriptors

    settings = settings_from(args)
    db = open_db(settings)
    variants = _methods(args)
    common = {"task": args.task, "preset": args.preset, "policy": args.policy, "seed": args.seed}
    if args.steps is not None:
        common["steps"] = args.steps
    demos_job, descriptor_job = _shared_jobs(db, args, variants)
    shards = args.shards or settings.workers
    evaluations = []
    for variant in variants:
        cfg = {**common, **variant, "demos_job_id": demos_job}
        parents = [demos_job]
        if needs_descriptors(variant["representation"]) and descriptor_job is not None:
            cfg["descriptor_job_id"] = descriptor_job
            parents.append(descriptor_job)
        policy_job = submit(db, "train_policy", cfg, parents)
        eval_cfg = {"policy_job_id": policy_job, "rollouts": args.rollouts, "seed": args.test_seed, "shards": shards}
        evaluations.append((variant, policy_job, submit(db, "evaluate", eval_cfg, [policy_job])))
    # Only what this command queued (a given demos or descriptor job may have other descendants).
    roots = [demos_job] if args.demos_job is None else []
    roots += [descriptor_job] if descriptor_job is not None and args.descriptor_job is None else []
    roots += [job for _, policy_job, eval_job in evaluations for job in (policy_job, eval_job)]
    ran = run_jobs(settings, db, roots, max(0, shards - 1), [eval_job for _, _, eval_job in evaluations])
    table = compare_table(db, args.task, evaluations, ran)
    table.update(demos_job_id=demos_job, descriptor_job_id=descriptor_job, preset=args.preset, policy=args.policy)
    table.update(seed=args.seed, test_seed=args.test_seed)
    table["markdown"] += f"\n\nseed {args.seed} (demonstrations, policies), test seed {args.test_seed} (evaluations)"
    stored = store_table(db, settings.data_dir, table)
    print(table["markdown"])
    print(json.dumps({**{k: v for k, v in table.items() if k != "markdown"}, "stored": stored}, default=str))
    return 0 if all(r["success_rate"] is not None for r in table["rows"]) else 1


def _table1_command(args: argparse.Namespace, tasks: list[str], methods: list[str]) -> str:
    """The command line that reproduces (or resumes) this run."""
    parts = [
        "vmc experiment table1",
        f"--tasks {','.join(tasks)}",
        f"--methods {','.join(methods)}",
        f"--preset {args.preset}",
        f"--seeds {args.seeds}",
        f"--first-seed {_first_seed(args)}",
        f"--rollouts {args.rollouts}",
        f"--demo-seed {args.demo_seed}",
        f"--test-seed {args.test_seed}",
    ]
    if args.demos is not None:
        parts.append(f"--demos {args.demos}")
    if args.steps is not None:
        parts.append(f"--steps {args.steps}")
    return " ".join(parts)


def _first_seed(args: argparse.Namespace) -> int:
    return args.demo_seed if args.first_seed is None else args.first_seed


def _policy_seeds(args: argparse.Namespace) -> list[int]:
    """Every cell's policy seeds: first seed .. first seed + N - 1 (the first seed is the demo seed unless given)."""
    return list(range(_first_seed(args), _first_seed(args) + args.seeds))


def _plan_table1(
    db: Any, args: argparse.Namespace, tasks: list[str], methods: list[str], shards: int, counts: dict[str, int]
) -> tuple[list[int], list[PlannedCell]]:
    """Every cell's jobs, reused where a finished or running one has the same config: (shared jobs, plan)."""
    from server.services import experiment_table as et
    from server.services.experiment_runs import reuse_or_submit

    plan: list[PlannedCell] = []
    shared: list[int] = []  # demos and descriptor jobs
    for task in tasks:
        demos_cfg = et.demos_config(task, methods, args.preset, args.demos, args.demo_seed)
        demos_job = reuse_or_submit(db, "generate_demos", demos_cfg, [], counts)
        descriptor_job = None
        if any(et.needs_descriptors(m) for m in methods):
            descriptor_cfg = et.descriptor_config(task, args.preset, demos_job)
            descriptor_job = reuse_or_submit(db, "train_descriptors", descriptor_cfg, [demos_job], counts)
        shared += [demos_job] + ([descriptor_job] if descriptor_job is not None else [])
        for method in methods:
            parents = [demos_job] + ([descriptor_job] if et.needs_descriptors(method) and descriptor_job else [])
            for seed in _policy_seeds(args):
                policy_cfg = et.policy_config(
                    task, method, args.preset, seed, args.steps, args.demos, demos_job, descriptor_job
                )
                policy_job = reuse_or_submit(db, "train_policy", policy_cfg, parents, counts)
                eval_cfg = et.evaluate_config(policy_job, args.rollouts, args.test_seed, shards)
                evaluate_job = reuse_or_submit(db, "evaluate", eval_cfg, [policy_job], counts)
                plan.append((task, method, seed, demos_job, policy_job, evaluate_job))
    return shared, plan


def cmd_experiment_table1(args: argparse.Namespace) -> int:
    """Every Table I cell as dependent jobs (reusing finished ones), run to the end, then the results page."""
    from server.bench.machine import reference_ms, source_commit
    from server.services import experiment_table as et
    from server.services.experiment_runs import jobs_to_run, load_cells, requeue_lost
    from sim.atomic_io import atomic_write_bytes

    settings = settings_from(args)
    db = open_db(settings)
    tasks = et.parse_names(args.tasks, et.TASKS, "--tasks")
    methods = et.parse_names(args.methods, et.METHODS, "--methods")
    if args.seeds < 1:
        raise SystemExit("--seeds must be at least 1")
    reference_start = reference_ms()
    requeue_lost(db)
    shards = args.shards or settings.workers
    counts = {"reused": 0, "queued": 0}
    shared, plan = _plan_table1(db, args, tasks, methods, shards, counts)
    print(f"table1: {len(plan)} cells; {counts['reused']} jobs reused, {counts['queued']} queued", flush=True)
    evaluations = [row[5] for row in plan]  # the plan's jobs and the shards these queue, nobody else's dependants
    run_jobs(settings, db, jobs_to_run(db, shared, plan), max(0, shards - 1), evaluations)
    runs = load_cells(db, plan)
    meta = {
        "command": _table1_command(args, tasks, methods),
        "commit": source_commit(),
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "preset": args.preset,
        "steps": args.steps,
        "demo_seed": args.demo_seed,
        "seeds": _policy_seeds(args),
        "test_seed": args.test_seed,
        "rollouts": args.rollouts,
        "machine_reference_ms": {"start": reference_start, "end": reference_ms()},
    }
    path = Path(args.results or f"docs/results/{datetime.now(UTC).strftime('%Y-%m-%d')}-table1.md")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, et.render_page(runs, tasks, methods, meta).encode())
    print(et.table_markdown(runs, tasks, methods))
    cells = [vars(r) for r in runs]
    print(json.dumps({**meta, "page": str(path), "jobs": counts, "cells": cells}, default=str))
    return 0 if all(r.success_rate is not None for r in runs) else 1


def register(sub: Any) -> None:
    group = add_group(sub, "experiment", "method comparisons")
    compare_help = "demos -> descriptors -> policies -> evaluations as jobs, then a table like Table I"
    p = add_verb(group, "compare", cmd_experiment_compare, compare_help)
    p.add_argument("--task", default="reach_tr")
    p.add_argument("--demos", type=int, default=30, help="demonstrations to record")
    p.add_argument("--demos-job", type=int, help="use this generate_demos job's episodes instead of recording")
    p.add_argument("--descriptor-job", type=int, help="use this train_descriptors job instead of training one")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument(
        "--methods",
        help="comma-separated representations (default gt_2d,dd_2d,e2e,ae), each with optional :key=value "
        "settings, e.g. dd_2d:second_camera=right",
    )
    p.add_argument("--policy", choices=["mlp", "lstm"], default="mlp")
    p.add_argument("--steps", type=int, help="policy training steps (default: the preset's)")
    p.add_argument("--ablation", choices=["noise"], help="noise: each method with and without noise augmentation")
    p.add_argument("--rollouts", type=int, default=50)
    p.add_argument("--shards", type=int, help="parallel rollout jobs per evaluation (default: VMC_WORKERS)")
    p.add_argument("--seed", type=int, default=0, help="seed of the demonstrations and the policies")
    p.add_argument("--test-seed", type=int, default=1000, help="test configuration i uses test seed + i")

    table1_help = "the paper's Table I: every (task, method, seed) cell as jobs, reusing finished ones, then a page"
    p = add_verb(group, "table1", cmd_experiment_table1, table1_help)
    p.add_argument("--tasks", help="comma-separated tasks (default reach_t,reach_tr,push_box,push_plate)")
    p.add_argument("--methods", help="comma-separated methods (default gt_3d,gt_2d,dd_2d,dd_3d,ae,e2e)")
    p.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    p.add_argument("--seeds", type=int, default=1, help="policy seeds per cell (first seed .. first seed + N - 1)")
    p.add_argument(
        "--first-seed", type=int, help="the first policy seed (default: the demo seed); adds seeds to an earlier run"
    )
    p.add_argument("--rollouts", type=int, default=50, help="test configurations per policy")
    p.add_argument("--demos", type=int, help="demonstrations per task (default: the task's recipe, 50; push_plate 600)")
    p.add_argument("--demo-seed", type=int, default=0, help="demonstration i uses demo seed + i")
    p.add_argument("--test-seed", type=int, default=1000, help="test configuration i uses test seed + i")
    p.add_argument("--steps", type=int, help="policy training steps (default: the task's recipe or the preset's)")
    p.add_argument("--shards", type=int, help="parallel rollout jobs per evaluation (default: VMC_WORKERS)")
    p.add_argument("--results", help="results page to write (default docs/results/<date>-table1.md)")
