"""bench_runs: the figures of every `vmc bench` run, drawn across runs by the dashboard

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-18 18:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

import server.db.base

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "bench_runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("commit", sa.String(length=64), nullable=False),
        sa.Column("figures", sa.JSON(), nullable=False),
        sa.Column("created_at", server.db.base.UTCDateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_bench_runs")),
        sqlite_autoincrement=True,
    )
    op.create_index(op.f("ix_bench_runs_name"), "bench_runs", ["name"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_bench_runs_name"), table_name="bench_runs")
    op.drop_table("bench_runs")
