"""metrics: one point per (job, name, step); the duplicates a resumed job left are removed

A job resumed from a checkpoint repeats the steps after it and used to store their metric points a second time.
The newest point of each (job, name, step) is kept (it belongs to the run that went on), the others are deleted,
and the series index becomes unique so that workers can write points with an upsert.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-20 12:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

COLUMNS = ["job_id", "name", "step"]


def upgrade() -> None:
    op.execute(sa.text("DELETE FROM metrics WHERE id NOT IN (SELECT MAX(id) FROM metrics GROUP BY job_id, name, step)"))
    op.drop_index("ix_metrics_series", table_name="metrics")
    op.create_index("uq_metrics_series", "metrics", COLUMNS, unique=True)


def downgrade() -> None:
    op.drop_index("uq_metrics_series", table_name="metrics")
    op.create_index("ix_metrics_series", "metrics", COLUMNS, unique=False)
