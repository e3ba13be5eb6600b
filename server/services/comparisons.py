"""`vmc experiment compare`'s table: one row per method from its policy and evaluation jobs, stored as artifacts."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from server.db.engine import Database


def _evaluation_jobs(jobs: dict[int, Any], evaluation_id: int | None) -> list[Any]:
    """The rollout shards and the summary job `evaluate` queued for `evaluation_id`."""
    if evaluation_id is None:
        return []
    kinds = ("evaluate_rollouts", "summarize_evaluation")
    return [
        j for _, j in sorted(jobs.items()) if j.kind in kinds and (j.config or {}).get("evaluation_id") == evaluation_id
    ]


def _row(db: Database, variant: dict[str, Any], policy_job: int, eval_job: int, jobs: dict[int, Any]) -> dict[str, Any]:
    from server.db.models import Evaluation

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
                rate, ci95 = ev.success_rate, ev.config.get("ci95")
                row.update(method=ev.method, success_rate=rate, ci95=ci95, rollouts=ev.rollout_count)
    return row


def compare_table(db: Database, task: str, evaluations: list[Any], jobs: dict[int, Any]) -> dict[str, Any]:
    """Rows shaped like the paper's Table I: method, success %, its 95 % interval, rollouts."""
    rows = [_row(db, variant, policy_job, eval_job, jobs) for variant, policy_job, eval_job in evaluations]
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
