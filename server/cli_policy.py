"""`vmc train policy`, `vmc eval`, `vmc experiment compare` and `vmc experiment table1`: policy jobs run from the
command line."""

from __future__ import annotations

import argparse
import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from server.db.engine import Database
from server.settings import Settings

DEFAULT_METHODS = ("gt_2d", "dd_2d", "e2e", "ae")


def _bar(settings: Settings, db: Database, roots: list[int], helpers: int) -> dict[int, Any]:
    from tqdm import tqdm

    from server.job_runner import run_tree

    with tqdm(total=1000, bar_format="{desc} {bar}| {postfix}") as bar:

        def show(job_id: int, kind: str, fraction: float, message: str | None) -> None:
            bar.set_description_str(f"{kind} (job {job_id})")
            bar.n = int(1000 * fraction)
            bar.set_postfix_str(message or "", refresh=True)

        return run_tree(settings, db, roots, helpers, show)


def _submit(db: Database, kind: str, config: dict[str, Any], depends_on: list[int] | None = None) -> int:
    from server.jobs.catalogue import BUILTIN
    from server.schemas.jobs import JobCreate
    from server.services import jobs

    with db.write() as s:
        return jobs.submit(s, JobCreate(kind=kind, config=config, depends_on=depends_on or []), BUILTIN).id


def policy_config_from_args(args: argparse.Namespace, parse_set: Any) -> dict[str, Any]:
    config: dict[str, Any] = json.loads(args.config) if args.config else {}
    config.update(parse_set(args.set or []))
    from server.cli_flags import POLICY_FLAGS, model_args

    config.update(model_args(args, POLICY_FLAGS))
    if args.no_noise:
        config["noise"] = {**config.get("noise", {}), "enabled": False}
    return config


def _outcome(job: Any) -> dict[str, Any]:
    return {"status": job.status, "message": job.message, "error": job.error}


def cmd_train_policy(settings: Settings, db: Database, config: dict[str, Any], ensemble: int = 1) -> int:
    """One policy; with `ensemble` K > 1, K policies (seeds seed .. seed + K - 1) and the ensemble of them."""
    if ensemble < 1:
        raise SystemExit("--ensemble must be at least 1")
    seed = int(config.get("seed", 0))
    job_ids = [
        _submit(db, "train_policy", {**config, "seed": seed + i} if ensemble > 1 else config) for i in range(ensemble)
    ]
    if ensemble > 1:
        job_ids.append(_submit(db, "ensemble_policy", {"policy_job_ids": job_ids}, job_ids))
    jobs = _bar(settings, db, job_ids, max(0, min(ensemble, settings.workers) - 1))
    for job_id in job_ids:
        job = jobs[job_id]
        result = job.result or {}
        print(json.dumps({"job": job_id, **_outcome(job), "result": result}, default=str))
    return 0 if all(jobs[j].status == "succeeded" for j in job_ids) else 1


def cmd_train_ensemble(settings: Settings, db: Database, policy_job_ids: list[int]) -> int:
    """The ensemble of trained (or still training) policies: waits for them, then combines them."""
    job_id = _submit(db, "ensemble_policy", {"policy_job_ids": policy_job_ids}, policy_job_ids)
    jobs = _bar(settings, db, [job_id], 0)
    job = jobs[job_id]
    print(json.dumps({"job": job_id, **_outcome(job), "result": job.result}, default=str))
    return 0 if job.status == "succeeded" else 1


def _evaluation_summary(jobs: dict[int, Any]) -> dict[str, Any] | None:
    summaries = [j for j in jobs.values() if j.kind == "summarize_evaluation"]
    if not summaries or summaries[-1].result is None:
        return None
    return dict(summaries[-1].result)


def cmd_eval(settings: Settings, db: Database, config: dict[str, Any]) -> int:
    shards = int(config.get("shards") or max(1, settings.workers))
    config["shards"] = shards
    # Waits for a policy job still training; a failed or cancelled one is refused before anything is queued.
    parents = [int(config["policy_job_id"])] if config.get("policy_job_id") is not None else []
    job_id = _submit(db, "evaluate", config, parents)
    jobs = _bar(settings, db, [job_id], shards - 1)
    summary = _evaluation_summary(jobs)
    failed = [f"job {j.id} ({j.kind}): {j.error or j.status}" for j in jobs.values() if j.status != "succeeded"]
    print(json.dumps({"job": job_id, "summary": summary, "failed": failed}, default=str))
    return 0 if summary is not None and not failed else 1


def _methods(args: argparse.Namespace, parse_set: Any) -> list[dict[str, Any]]:
    """`--methods gt_2d,dd_2d:second_camera=right` -> one policy config per method; `:key=value` sets any
    train_policy field of that method (parsed by `parse_set`, as `--set` is)."""
    names = [m.strip() for m in (args.methods or ",".join(DEFAULT_METHODS)).split(",") if m.strip()]
    variants = []
    for name in names:
        representation, *overrides = name.split(":")
        variant = {**parse_set(overrides), "representation": representation}
        variants.append(variant)
        if args.ablation == "noise":
            variants.append({**variant, "noise": {**variant.get("noise", {}), "enabled": False}})
    return variants


def cmd_experiment_compare(settings: Settings, db: Database, args: argparse.Namespace, parse_set: Any) -> int:
    """Demonstrations -> descriptors -> one policy per method -> evaluations, as dependent jobs; then the table."""
    from ml.policies.config import DESCRIPTOR_REPRESENTATIONS
    from sim.scenario import POLICY_RESOLUTION

    variants = _methods(args, parse_set)
    common = {"task": args.task, "preset": args.preset, "policy": args.policy, "seed": args.seed}
    if args.steps is not None:
        common["steps"] = args.steps
    demos_job = args.demos_job
    if demos_job is None:
        demos_cfg: dict[str, Any] = {"task": args.task, "episodes": args.demos, "split": "train", "seed": args.seed}
        if args.preset == "cpu":
            demos_cfg["resolution"] = list(POLICY_RESOLUTION)  # the cpu presets' image size
        demos_job = _submit(db, "generate_demos", demos_cfg)
    descriptor_job = args.descriptor_job
    needs_descriptors = any(v["representation"] in DESCRIPTOR_REPRESENTATIONS for v in variants)
    if needs_descriptors and descriptor_job is None:
        descriptor_cfg = {"task": args.task, "preset": args.preset, "demos_job_id": demos_job}
        descriptor_job = _submit(db, "train_descriptors", descriptor_cfg, [demos_job])
    evaluations = []
    for variant in variants:
        cfg = {**common, **variant, "demos_job_id": demos_job}
        parents = [demos_job]
        if variant["representation"] in DESCRIPTOR_REPRESENTATIONS:
            cfg["descriptor_job_id"] = descriptor_job
            parents.append(descriptor_job)
        policy_job = _submit(db, "train_policy", cfg, parents)
        eval_cfg = {
            "policy_job_id": policy_job,
            "rollouts": args.rollouts,
            "seed": args.test_seed,
            "shards": args.shards or settings.workers,
        }
        evaluations.append((variant, policy_job, _submit(db, "evaluate", eval_cfg, [policy_job])))
    # Only what this command queued (a given demos or descriptor job may have other descendants).
    roots = [demos_job] if args.demos_job is None else []
    roots += [descriptor_job] if descriptor_job is not None and args.descriptor_job is None else []
    roots += [job for _, policy_job, eval_job in evaluations for job in (policy_job, eval_job)]
    jobs = _bar(settings, db, roots, max(0, (args.shards or settings.workers) - 1))
    table = compare_table(db, args.task, evaluations, jobs)
    table.update(demos_job_id=demos_job, descriptor_job_id=descriptor_job, preset=args.preset, policy=args.policy)
    table.update(seed=args.seed, test_seed=args.test_seed)
    table["markdown"] += f"\n\nseed {args.seed} (demonstrations, policies), test seed {args.test_seed} (evaluations)"
    stored = store_table(db, settings.data_dir, table)
    print(table["markdown"])
    print(json.dumps({**{k: v for k, v in table.items() if k != "markdown"}, "stored": stored}, default=str))
    return 0 if all(r["success_rate"] is not None for r in table["rows"]) else 1


def _evaluation_jobs(jobs: dict[int, Any], evaluation_id: int | None) -> list[Any]:
    """The rollout shards and the summary job `evaluate` queued for `evaluation_id`."""
    if evaluation_id is None:
        return []
    kinds = ("evaluate_rollouts", "summarize_evaluation")
    return [
        j for _, j in sorted(jobs.items()) if j.kind in kinds and (j.config or {}).get("evaluation_id") == evaluation_id
    ]


def compare_table(db: Database, task: str, evaluations: list[Any], jobs: dict[int, Any]) -> dict[str, Any]:
    """Rows shaped like the paper's Table I: method, success %, its 95 % interval, rollouts."""
    from server.db.models import Evaluation

    rows = []
    for variant, policy_job, eval_job in evaluations:
        result = jobs.get(eval_job)
        evaluation_id = (result.result or {}).get("evaluation_id") if result is not None else None
        row: dict[str, Any] = {
            "representation": variant["representation"],
            "noise": variant.get("noise", {}).get("enabled", True),
            "policy_job_id": policy_job,
            "evaluate_job_id": eval_job,
            "evaluation_id": evaluation_id,
            "method": None,
            "success_rate": None,
            "ci95": None,
            "rollouts": 0,
            "errors": [
                f"job {j.id} ({j.kind}): {j.error or j.status}"  # a cancelled job has no error text
                for j in [jobs.get(policy_job), result, *_evaluation_jobs(jobs, evaluation_id)]
                if j is not None and j.status != "succeeded"
            ],
        }
        if evaluation_id is not None:
            with db.read() as s:
                ev = s.get(Evaluation, evaluation_id)
                if ev is not None:
                    row.update(
                        method=ev.method,
                        success_rate=ev.success_rate,
                        ci95=ev.config.get("ci95"),
                        rollouts=ev.rollout_count,
                    )
        rows.append(row)
    lines = [f"| method | {task} success % | 95 % interval | rollouts |", "|---|---|---|---|"]
    for r in rows:
        rate = "-" if r["success_rate"] is None else f"{100 * r['success_rate']:.1f}"
        ci = "-" if not r["ci95"] else f"{100 * r['ci95'][0]:.1f}-{100 * r['ci95'][1]:.1f}"
        failed = (
            f" (failed: {r['errors'][0].splitlines()[0][:160]})" if r["errors"] and r["success_rate"] is None else ""
        )
        lines.append(f"| {r['method'] or r['representation']}{failed} | {rate} | {ci} | {r['rollouts']} |")
    return {"task": task, "rows": rows, "markdown": "\n".join(lines)}


def store_table(db: Database, data_dir: Path, table: dict[str, Any]) -> dict[str, Any]:
    """Write the table as JSON and Markdown under `experiments/` and register both as artifacts."""
    from server.services import artifacts
    from sim.atomic_io import atomic_write_bytes

    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    folder = data_dir.resolve() / "experiments"
    folder.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": folder / f"compare_{table['task']}_{stamp}.json",
        "markdown": folder / f"compare_{table['task']}_{stamp}.md",
    }
    atomic_write_bytes(paths["json"], json.dumps(table, default=str).encode())
    atomic_write_bytes(paths["markdown"], (table["markdown"] + "\n").encode())
    ids = {}
    with db.write() as s:
        for fmt, path in paths.items():
            meta = {"task": table["task"], "format": fmt}
            ids[fmt] = artifacts.register(s, data_dir, path, "comparison", meta=meta).id
    return {"artifact_ids": ids, "paths": {k: str(v) for k, v in paths.items()}}


# Fields that change how an evaluation is spread over workers, not what it measures: a finished cell is reused
# whatever number of shards it ran in.
_NOT_IDENTITY = {"evaluate": frozenset({"shards"})}


def _identity(kind: str, config: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in _NOT_IDENTITY.get(kind, frozenset())}


def _evaluation_alive(session: Any, job: Any) -> bool:
    """An evaluate job whose shards and summary have not failed (done, or still on their way)."""
    from server.db.models import Job, JobStatus
    from server.jobs.evaluate import EvaluateResult

    result = EvaluateResult.model_validate(job.result) if job.result else None
    if result is None:
        return False  # a succeeded evaluate job without its shards: nothing to reuse
    for child_id in [*result.shard_job_ids, result.summary_job_id]:
        child = session.get(Job, child_id)
        if child is None or child.status in (JobStatus.failed, JobStatus.cancelled):
            return False
    return True


def reuse_or_submit(
    db: Database, kind: str, config: dict[str, Any], depends_on: list[int], counts: dict[str, int]
) -> int:
    """The newest job of `kind` with this resolved config that succeeded (or is still on its way), else a new one."""
    from sqlalchemy import select

    from server.db.models import Job, JobStatus
    from server.jobs.catalogue import BUILTIN

    wanted = _identity(kind, BUILTIN.get(kind).validate_config(config).model_dump(mode="json"))
    with db.read() as s:
        same = [
            j
            for j in s.scalars(select(Job).where(Job.kind == kind).order_by(Job.id.desc()))
            if _identity(kind, j.config) == wanted
        ]
        alive = [j for j in same if j.status not in (JobStatus.failed, JobStatus.cancelled)]
        if kind == "evaluate":
            alive = [j for j in alive if j.status is not JobStatus.succeeded or _evaluation_alive(s, j)]
        found = next((j for j in alive if j.status is JobStatus.succeeded), alive[0] if alive else None)
        if found is not None:
            counts["reused"] += 1
            return found.id
    counts["queued"] += 1
    return _submit(db, kind, config, depends_on)


def _table1_command(args: argparse.Namespace, tasks: list[str], methods: list[str]) -> str:
    """The command line that reproduces (or resumes) this run."""
    parts = [
        "vmc experiment table1",
        f"--tasks {','.join(tasks)}",
        f"--methods {','.join(methods)}",
        f"--preset {args.preset}",
        f"--seeds {args.seeds}",
        f"--rollouts {args.rollouts}",
        f"--demos {args.demos}",
        f"--demo-seed {args.demo_seed}",
        f"--test-seed {args.test_seed}",
    ]
    if args.steps is not None:
        parts.append(f"--steps {args.steps}")
    return " ".join(parts)


def _requeue_lost(db: Database) -> None:
    """Put back in the queue the jobs of a run that was killed (lease expired), so that this run takes them up."""
    from server.db.base import utcnow
    from server.queue.leases import requeue_expired

    with db.write() as s:
        requeue_expired(db, s, utcnow())


def load_cells(db: Database, plan: list[tuple[str, str, int, int, int, int]]) -> list[Any]:
    """Each planned (task, method, seed, demos job, policy job, evaluate job) as a CellRun from its rows."""
    from server.db.models import Evaluation, Job
    from server.jobs.evaluate import EvaluateResult
    from server.services.experiment_table import cell_run

    runs = []
    with db.read() as s:
        for task, method, seed, demos_id, policy_id, evaluate_id in plan:
            evaluate = s.get(Job, evaluate_id)
            result = EvaluateResult.model_validate(evaluate.result) if evaluate and evaluate.result else None
            evaluation = s.get(Evaluation, result.evaluation_id) if result is not None else None
            children = [] if result is None else [s.get(Job, i) for i in [*result.shard_job_ids, result.summary_job_id]]
            runs.append(
                cell_run(
                    task,
                    method,
                    seed,
                    s.get(Job, demos_id),
                    s.get(Job, policy_id),
                    evaluate,
                    evaluation,
                    [c for c in children if c is not None],
                )
            )
    return runs


def _roots(db: Database, shared: list[int], plan: list[tuple[str, str, int, int, int, int]]) -> list[int]:
    """The jobs to run: every evaluation (its shards may be waiting) and each unfinished job of the plan; a finished
    demos, descriptor or policy job is left out, for its other dependants are not this table's."""
    from server.db.models import Job
    from server.job_runner import FINISHED

    ids = {*shared, *(row[4] for row in plan)}
    with db.read() as s:
        jobs = [s.get(Job, i) for i in sorted(ids)]
        unfinished = [j.id for j in jobs if j is not None and j.status not in FINISHED]
    return sorted({*unfinished, *(row[5] for row in plan)})


def cmd_experiment_table1(settings: Settings, db: Database, args: argparse.Namespace) -> int:
    """Every Table I cell as dependent jobs (reusing finished ones), run to the end, then the results page."""
    from server.bench.machine import reference_ms, source_commit
    from server.services import experiment_table as et

    tasks = et.parse_names(args.tasks, et.TASKS, "--tasks")
    methods = et.parse_names(args.methods, et.METHODS, "--methods")
    if args.seeds < 1:
        raise SystemExit("--seeds must be at least 1")
    reference_start = reference_ms()
    _requeue_lost(db)
    shards = args.shards or settings.workers
    counts = {"reused": 0, "queued": 0}
    plan: list[tuple[str, str, int, int, int, int]] = []
    shared: list[int] = []  # demos and descriptor jobs
    for task in tasks:
        demos_cfg = et.demos_config(task, methods, args.preset, args.demos, args.demo_seed)
        demos_job = reuse_or_submit(db, "generate_demos", demos_cfg, [], counts)
        descriptor_job = None
        if any(m in et.DESCRIPTOR_METHODS for m in methods):
            descriptor_cfg = et.descriptor_config(task, args.preset, demos_job)
            descriptor_job = reuse_or_submit(db, "train_descriptors", descriptor_cfg, [demos_job], counts)
        shared += [demos_job] + ([descriptor_job] if descriptor_job is not None else [])
        for method in methods:
            parents = [demos_job] + ([descriptor_job] if method in et.DESCRIPTOR_METHODS and descriptor_job else [])
            for i in range(args.seeds):
                seed = args.demo_seed + i
                policy_cfg = et.policy_config(
                    task, method, args.preset, seed, args.steps, args.demos, demos_job, descriptor_job
                )
                policy_job = reuse_or_submit(db, "train_policy", policy_cfg, parents, counts)
                eval_cfg = et.evaluate_config(policy_job, args.rollouts, args.test_seed, shards)
                evaluate_job = reuse_or_submit(db, "evaluate", eval_cfg, [policy_job], counts)
                plan.append((task, method, seed, demos_job, policy_job, evaluate_job))
    print(f"table1: {len(plan)} cells; {counts['reused']} jobs reused, {counts['queued']} queued", flush=True)
    roots = _roots(db, shared, plan)
    _bar(settings, db, roots, max(0, shards - 1))
    runs = load_cells(db, plan)
    meta = {
        "command": _table1_command(args, tasks, methods),
        "commit": source_commit(),
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "preset": args.preset,
        "steps": args.steps,
        "demo_seed": args.demo_seed,
        "seeds": [args.demo_seed + i for i in range(args.seeds)],
        "test_seed": args.test_seed,
        "rollouts": args.rollouts,
        "machine_reference_ms": {"start": reference_start, "end": reference_ms()},
    }
    page = et.render_page(runs, tasks, methods, meta)
    path = Path(args.results or f"docs/results/{datetime.now(UTC).strftime('%Y-%m-%d')}-table1.md")
    from sim.atomic_io import atomic_write_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, page.encode())
    print(et.table_markdown(runs, tasks, methods))
    cells = [vars(r) for r in runs]
    print(json.dumps({**meta, "page": str(path), "jobs": counts, "cells": cells}, default=str))
    return 0 if all(r.success_rate is not None for r in runs) else 1
