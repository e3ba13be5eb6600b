"""`metrics`: scalar series a job reports (loss curves), one row per (job, name, step)."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import Float, ForeignKey, Index, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from server.db.base import NEVER_REUSE_IDS, Base, utcnow


class Metric(Base):
    __tablename__ = "metrics"
    # Unique: a resumed job repeats the steps after its last checkpoint, and their points replace the first ones.
    __table_args__ = (Index("uq_metrics_series", "job_id", "name", "step", unique=True), NEVER_REUSE_IDS)

    id: Mapped[int] = mapped_column(primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    step: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(100))
    value: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
