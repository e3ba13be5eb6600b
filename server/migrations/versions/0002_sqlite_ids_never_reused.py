"""SQLite ids are never reused: the tables with an integer id become AUTOINCREMENT

SQLite cannot add AUTOINCREMENT to a table in place, so each table is rebuilt (a new table, the rows copied, the
old one dropped, the new one renamed; Alembic's batch "recreate"). `server/db/migrate.py` switches foreign keys
off around the migration, as SQLite's own procedure asks: with them on, dropping a parent table would cascade
into its children. PostgreSQL's sequences never reuse ids and are left as they are.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16 20:40:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

TABLES = ("tasks", "jobs", "artifacts", "episodes", "metrics", "evaluations", "rollouts")


def _rebuild(autoincrement: bool) -> None:
    if op.get_bind().dialect.name != "sqlite":
        return
    for table in TABLES:
        with op.batch_alter_table(table, recreate="always", table_kwargs={"sqlite_autoincrement": autoincrement}):
            pass


def upgrade() -> None:
    _rebuild(True)


def downgrade() -> None:
    _rebuild(False)
