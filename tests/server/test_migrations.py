"""Migrations create exactly the schema the models describe; SQLite runs with the pragmas the queue needs."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import delete, func, inspect, select, text
from sqlalchemy.exc import IntegrityError

import server.db.models  # noqa: F401
from server.db.base import Base
from server.db.engine import Database
from server.db.migrate import current_revision, upgrade
from server.db.models import Artifact, Job, JobDependency, Task
from tests.old_rows import old_job


def test_models_and_migrations_agree(database_url: str) -> None:
    db = Database.from_url(database_url)
    upgrade(db.engine)
    assert current_revision(db.engine) is not None
    with db.engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)
    assert diff == [], f"models and migrations disagree; write a migration: {diff}"
    tables = set(inspect(db.engine).get_table_names())
    assert set(Base.metadata.tables) <= tables


def test_upgrade_is_idempotent_and_seeds_the_paper_tasks(db: Database) -> None:
    from server.services.tasks import seed_paper_tasks

    upgrade(db.engine)
    with db.write() as s:
        assert seed_paper_tasks(s) == []
    with db.read() as s:
        names = set(s.scalars(select(Task.name)).all())
    assert names == {"reach_t", "reach_tr", "push_box", "push_plate"}


def test_sqlite_pragmas(tmp_path: object) -> None:
    db = Database.from_url(f"sqlite:///{tmp_path}/p.db")
    with db.engine.connect() as conn:
        assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
        assert conn.execute(text("PRAGMA busy_timeout")).scalar() == 30000


def test_a_deleted_rows_id_is_never_given_to_a_new_row(db: Database) -> None:
    with db.write() as s:
        jobs = [Job(kind="count"), Job(kind="count")]
        s.add_all(jobs)
        s.flush()
        last = jobs[-1].id
        s.delete(jobs[-1])
    with db.write() as s:
        new = Job(kind="count")
        s.add(new)
        s.flush()
        assert new.id > last


def test_the_sqlite_rebuild_keeps_every_row_and_link_and_stops_reusing_ids(tmp_path: Path) -> None:
    """A database made at the first revision, with jobs, a dependency and an artifact, upgraded in place."""
    db = Database.from_url(f"sqlite:///{tmp_path}/old.db")
    upgrade(db.engine, "0001")
    with db.write() as s:
        ids = (old_job(s), old_job(s), old_job(s))
        s.add(JobDependency(job_id=ids[1], parent_id=ids[0]))
        s.add(Artifact(job_id=ids[0], kind="log", path="jobs/1/log.txt"))
    with db.write() as s:  # at 0001, SQLite hands the highest id out again once its row is gone
        s.execute(delete(Job).where(Job.id == ids[2]))

    upgrade(db.engine, "0002")

    assert current_revision(db.engine) == "0002"
    with db.read() as s:
        assert s.scalars(select(Job.id).order_by(Job.id)).all() == [ids[0], ids[1]]
        assert s.execute(select(JobDependency.job_id, JobDependency.parent_id)).all() == [(ids[1], ids[0])]
        assert s.scalars(select(Artifact.job_id)).all() == [ids[0]]
    with db.write() as s:
        new = old_job(s)
        assert new == ids[1] + 1  # the sequence starts after the rows kept; ids deleted before cannot be known
        s.execute(delete(Job).where(Job.id == new))
    with db.write() as s:
        assert old_job(s) == ids[1] + 2
    with db.engine.connect() as conn:  # foreign keys are enforced again, and cascade as before
        assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
    with pytest.raises(IntegrityError), db.write() as s:
        s.add(JobDependency(job_id=ids[0], parent_id=10_000))
    with db.write() as s:
        s.execute(delete(Job).where(Job.id == ids[0]))
    with db.read() as s:
        assert s.scalar(select(func.count()).select_from(JobDependency)) == 0
        assert s.scalars(select(Artifact.job_id)).all() == [None]


def test_commands_started_at_once_on_a_fresh_database_all_migrate_it(database_url: str) -> None:
    """`vmc` commands started together (two `vmc demos ...`, a server and its workers) each bring a fresh database
    to the newest revision: they take turns instead of failing on a locked database or a table made twice."""
    import subprocess
    import sys
    import time

    script = (
        "import sys, time\n"
        "from server.db.engine import Database\n"
        "from server.db.migrate import upgrade\n"
        "time.sleep(max(0.0, float(sys.argv[2]) - time.time()))\n"
        "upgrade(Database.from_url(sys.argv[1]).engine)\n"
    )
    start_at = str(time.time() + 4.0)
    procs = [
        subprocess.Popen([sys.executable, "-c", script, database_url, start_at], stderr=subprocess.PIPE, text=True)
        for _ in range(3)
    ]
    errors = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], errors
    db = Database.from_url(database_url)
    assert current_revision(db.engine) is not None
    with db.read() as s:
        assert s.scalar(select(func.count()).select_from(Job)) == 0
