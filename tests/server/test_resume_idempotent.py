"""A resumed job repeats the work after its last checkpoint without leaving duplicate metrics or artifacts."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from server.db.engine import Database
from server.db.migrate import current_revision, upgrade
from server.db.models import Metric
from server.queue import leases
from server.queue.context import JobContext
from server.services import jobs
from server.settings import Settings
from tests.old_rows import old_job
from tests.server.test_worker_processes import metric_points, submit


def write(path: Path) -> Path:
    path.write_bytes(b"png")
    return path


def test_a_point_reported_again_for_a_step_replaces_the_first(db: Database, settings: Settings) -> None:
    [job_id] = submit(db)
    claimed = leases.claim_next(db, "w", 30)
    assert claimed is not None
    ctx = JobContext(db, settings.data_dir, job_id, "w", 1, 30, 30)
    for step in range(3):
        ctx.metric(step, "count", 1.0)
    ctx.flush()
    ctx.metric(1, "count", 2.0)  # the same step, as a resumed run reports it again
    ctx.metric(2, "count", 3.0)
    ctx.metric(2, "count", 4.0)  # twice in one batch: the later one counts
    ctx.flush()
    assert metric_points(db, job_id) == [(0, 1.0), (1, 2.0), (2, 4.0)]


def test_registering_the_same_file_again_keeps_one_artifact(db: Database, settings: Settings) -> None:
    [job_id] = submit(db)
    assert leases.claim_next(db, "w", 30) is not None
    ctx = JobContext(db, settings.data_dir, job_id, "w", 1, 30, 30)
    model = ctx.job_dir / "model.pt"
    model.write_bytes(b"first")
    first = ctx.add_artifact("descriptor_model", model, {"step": 10})
    model.write_bytes(b"second run")  # the resumed attempt trains again and writes the file again
    again = ctx.add_artifact("descriptor_model", model, {"step": 20})
    other = ctx.add_artifact("plot", write(ctx.job_dir / "plot.png"))
    assert again == first and other != first
    with db.read() as s:
        rows, count = jobs.artifacts(s, job_id, 0, 100)
    kept = [a for a in rows if a.kind == "descriptor_model"]
    assert count == 2 and len(kept) == 1
    assert kept[0].size_bytes == len(b"second run") and kept[0].meta == {"step": 20}


def test_the_migration_keeps_the_newest_point_of_each_step_and_refuses_new_duplicates(database_url: str) -> None:
    """A database a resumed job left with repeated points, upgraded in place."""
    db = Database.from_url(database_url)
    upgrade(db.engine, "0002")
    with db.write() as s:
        job, other = old_job(s), old_job(s)
        points = [(job, 0, 1.0), (job, 1, 2.0), (job, 1, 20.0), (job, 1, 200.0), (other, 1, 5.0)]
        s.add_all(Metric(job_id=j, step=step, name="loss", value=v) for j, step, v in points)
        s.add(Metric(job_id=job, step=1, name="accuracy", value=0.5))
        ids = (job, other)

    upgrade(db.engine, "0003")

    assert current_revision(db.engine) == "0003"
    with db.read() as s:
        kept = s.execute(select(Metric.job_id, Metric.name, Metric.step, Metric.value).order_by(Metric.id)).all()
    assert sorted(kept) == sorted(
        [(ids[0], "loss", 0, 1.0), (ids[0], "loss", 1, 200.0), (ids[1], "loss", 1, 5.0), (ids[0], "accuracy", 1, 0.5)]
    )
    with pytest.raises(IntegrityError), db.write() as s:
        s.add(Metric(job_id=ids[0], step=0, name="loss", value=9.0))
    with db.read() as s:
        assert s.scalar(select(func.count()).select_from(Metric)) == 4
    db.engine.dispose()
