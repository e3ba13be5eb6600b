"""`workers`: every worker process that ran against this database, what it offers and when it was last heard of.

A worker writes its row when it starts, renews `heartbeat_at` while it waits for work and while it runs a job, and
marks the row stopped when it exits; one that died without saying so is a row whose heartbeat stopped.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from server.db.base import NEVER_REUSE_IDS, Base, utcnow


class WorkerProcess(Base):
    __tablename__ = "workers"
    __table_args__ = (NEVER_REUSE_IDS,)

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)  # the jobs' `worker_id`: host:pid:random
    host: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    offers: Mapped[str] = mapped_column(String(100), default="")  # canonical, as jobs.needs: "gpu,render"
    kinds: Mapped[str | None] = mapped_column(String(1000), default=None)  # `--kind` filter, comma-separated
    device: Mapped[str] = mapped_column(String(300), default="")  # where its networks run by default
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    heartbeat_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    stopped_at: Mapped[datetime | None] = mapped_column(default=None)  # set when it exited cleanly
