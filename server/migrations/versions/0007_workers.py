"""workers, installation, jobs.needs: workers on many machines, and the id that ties a data folder to its database

`workers`: one row per worker process (what it offers, host, pid, device, heartbeat). `installation`: one row with
a uuid that the data folder's marker file repeats (server/installation.py); it is made here, so every database
that reaches this revision has one. `jobs.needs`: what a job's worker must offer; jobs queued before it need nothing.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-24 12:00:00
"""

import uuid
from collections.abc import Sequence
from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import op

import server.db.base

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "workers",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("host", sa.String(length=255), nullable=False),
        sa.Column("pid", sa.Integer(), nullable=False),
        sa.Column("offers", sa.String(length=100), nullable=False),
        sa.Column("kinds", sa.String(length=1000), nullable=True),
        sa.Column("device", sa.String(length=300), nullable=False),
        sa.Column("started_at", server.db.base.UTCDateTime(timezone=True), nullable=False),
        sa.Column("heartbeat_at", server.db.base.UTCDateTime(timezone=True), nullable=False),
        sa.Column("stopped_at", server.db.base.UTCDateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_workers")),
        sa.UniqueConstraint("name", name=op.f("uq_workers_name")),
        sqlite_autoincrement=True,
    )
    op.create_index(op.f("ix_workers_heartbeat_at"), "workers", ["heartbeat_at"], unique=False)
    installation = op.create_table(
        "installation",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("installation_id", sa.String(length=36), nullable=False),
        sa.Column("created_at", server.db.base.UTCDateTime(timezone=True), nullable=False),
        sa.Column("marker_written_at", server.db.base.UTCDateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_installation")),
    )
    op.bulk_insert(installation, [{"id": 1, "installation_id": str(uuid.uuid4()), "created_at": datetime.now(UTC)}])
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("needs", sa.String(length=100), server_default="", nullable=False))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("needs")
    op.drop_table("installation")
    op.drop_index(op.f("ix_workers_heartbeat_at"), table_name="workers")
    op.drop_table("workers")
