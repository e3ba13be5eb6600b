"""Migrations create exactly the schema the models describe; SQLite runs with the pragmas the queue needs."""

from __future__ import annotations

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, select, text

import server.db.models  # noqa: F401
from server.db.base import Base
from server.db.engine import Database
from server.db.migrate import current_revision, upgrade
from server.db.models import Task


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
