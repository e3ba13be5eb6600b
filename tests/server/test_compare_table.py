"""The method comparison table says why a row has no success rate, whichever job of its evaluation failed."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import pytest

from server.db.engine import Database
from server.db.models import JobStatus
from server.services.comparisons import compare_table

pytestmark = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # no evaluation rows involved


def _job(job_id: int, kind: str, status: JobStatus, **extra: Any) -> SimpleNamespace:
    return SimpleNamespace(id=job_id, kind=kind, status=status, error=extra.pop("error", None), **extra)


def test_a_failed_rollout_shard_is_named_in_its_row(db: Database) -> None:
    ok = JobStatus.succeeded
    jobs = {
        1: _job(1, "train_policy", ok, config={}),
        2: _job(2, "evaluate", ok, config={}, result={"evaluation_id": 7}),
        3: _job(3, "evaluate_rollouts", ok, config={"evaluation_id": 7, "shard": 0}),
        4: _job(4, "evaluate_rollouts", JobStatus.failed, config={"evaluation_id": 7, "shard": 1}, error="boom\nmore"),
        5: _job(5, "summarize_evaluation", JobStatus.cancelled, config={"evaluation_id": 7}),
        6: _job(6, "evaluate_rollouts", JobStatus.failed, config={"evaluation_id": 8}, error="another evaluation"),
    }
    table = compare_table(db, "reach_tr", [({"representation": "gt_2d"}, 1, 2)], jobs)
    (row,) = table["rows"]
    assert row["success_rate"] is None
    assert row["errors"] == [
        "job 4 (evaluate_rollouts): boom\nmore",
        f"job 5 (summarize_evaluation): {JobStatus.cancelled}",
    ]
    assert "| gt_2d (failed: job 4 (evaluate_rollouts): boom) | - | - | 0 |" in table["markdown"]
