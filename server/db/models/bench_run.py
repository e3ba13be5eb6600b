"""`bench_runs`: what one `vmc bench` run printed, kept so that the dashboard can draw figures across runs."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import String
from sqlalchemy.orm import Mapped, mapped_column

from server.db.base import NEVER_REUSE_IDS, Base, utcnow


class BenchRun(Base):
    __tablename__ = "bench_runs"
    __table_args__ = (NEVER_REUSE_IDS,)

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(64), index=True)  # the benchmark: queue, sim, descriptors, ...
    commit: Mapped[str] = mapped_column(String(64))
    figures: Mapped[dict[str, Any]] = mapped_column()  # the JSON object the run printed
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
