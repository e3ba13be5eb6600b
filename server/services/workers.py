"""The workers table: a worker process registers when it starts, beats while it waits or works, and says when it
stops; the dashboard lists them with what they offer, and the queued jobs that no live worker can take.

A worker is live while its heartbeat is younger than one lease (`stale_after_s`): one that stopped beating for that
long lost its job to the queue too (server/queue/leases.py).
"""

from __future__ import annotations

from collections import defaultdict
from datetime import datetime, timedelta

from sqlalchemy import delete, func, select, update
from sqlalchemy.orm import Session

from server.db.base import utcnow
from server.db.models import Job, JobStatus, WorkerProcess
from server.queue import offers
from server.schemas.workers import WaitingJobsPublic, WorkerPublic, WorkersPublic, WorkerState
from server.services.paging import page

FORGET_AFTER = timedelta(days=7)  # rows of workers not heard from for this long are dropped when another starts


def register(
    session: Session, name: str, host: str, pid: int, offered: list[str], kinds: list[str] | None, device: str
) -> WorkerProcess:
    """The row of a worker that starts now (and the rows of long-gone workers dropped)."""
    now = utcnow()
    session.execute(delete(WorkerProcess).where(WorkerProcess.heartbeat_at < now - FORGET_AFTER))
    row = WorkerProcess(
        name=name,
        host=host,
        pid=pid,
        offers=offers.text(offered),
        kinds=",".join(kinds) if kinds else None,
        device=device,
        started_at=now,
        heartbeat_at=now,
    )
    session.add(row)
    session.flush()
    return row


def beat(session: Session, name: str) -> None:
    """The worker `name` is alive (idle or running a job)."""
    session.execute(update(WorkerProcess).where(WorkerProcess.name == name).values(heartbeat_at=utcnow()))


def mark_stopped(session: Session, name: str) -> None:
    """The worker `name` exits."""
    now = utcnow()
    session.execute(update(WorkerProcess).where(WorkerProcess.name == name).values(heartbeat_at=now, stopped_at=now))


def state_of(row: WorkerProcess, now: datetime, stale_after_s: float) -> WorkerState:
    if row.stopped_at is not None:
        return "stopped"
    return "running" if row.heartbeat_at >= now - timedelta(seconds=stale_after_s) else "lost"


def list_workers(session: Session, offset: int, limit: int, stale_after_s: float) -> WorkersPublic:
    """A page of workers (most recently heard from first) with their state and job, and the queued jobs by need."""
    now = utcnow()
    rows, count = page(session, select(WorkerProcess), offset, limit, WorkerProcess.heartbeat_at.desc())
    running = dict(
        session.execute(
            select(Job.worker_id, Job.id).where(
                Job.status == JobStatus.running, Job.worker_id.in_([r.name for r in rows])
            )
        ).all()
    )
    data = [
        WorkerPublic.model_validate(row).model_copy(
            update={"state": state_of(row, now, stale_after_s), "job_id": running.get(row.name)}
        )
        for row in rows
    ]
    return WorkersPublic(data=data, count=count, waiting=waiting_jobs(session, now, stale_after_s))


def waiting_jobs(session: Session, now: datetime, stale_after_s: float) -> list[WaitingJobsPublic]:
    """Queued jobs grouped by kind and needs, each with the number of live workers that could take them."""
    live = session.execute(
        select(WorkerProcess.offers, WorkerProcess.kinds).where(
            WorkerProcess.stopped_at.is_(None), WorkerProcess.heartbeat_at >= now - timedelta(seconds=stale_after_s)
        )
    ).all()
    groups = session.execute(
        select(Job.kind, Job.needs, func.count(), func.min(Job.id))
        .where(Job.status == JobStatus.queued)
        .group_by(Job.kind, Job.needs)
        .order_by(func.min(Job.id))
    ).all()
    takers: dict[tuple[str, str], int] = defaultdict(int)
    for kind, needs, _n, _oldest in groups:
        for offered, kinds in live:
            if offers.covers(offered, needs) and (not kinds or kind in kinds.split(",")):
                takers[(kind, needs)] += 1
    return [
        WaitingJobsPublic(
            kind=kind, needs=list(offers.parse(needs)), queued=n, oldest_job_id=oldest, workers=takers[(kind, needs)]
        )
        for kind, needs, n, oldest in groups
    ]
