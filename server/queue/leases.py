"""Claiming, heartbeats and finishing: every state change of a job in the queue, each one transaction.

Claiming is atomic: PostgreSQL locks the chosen row with `FOR UPDATE SKIP LOCKED` (workers skip each other's
rows); SQLite serializes writers with `BEGIN IMMEDIATE` (see server/db/engine.py).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import Select, and_, exists, select, update
from sqlalchemy.orm import Session, aliased

from server.db.base import utcnow
from server.db.engine import Database
from server.db.models import Job, JobDependency, JobStatus
from server.queue import offers as offered


@dataclass(frozen=True)
class ClaimedJob:
    """What a worker needs to run a job it now holds."""

    id: int
    kind: str
    config: dict[str, Any]
    attempt: int
    max_attempts: int


@dataclass(frozen=True)
class Heartbeat:
    """The answer to a heartbeat: whether the lease is still ours and whether cancellation was asked."""

    lease_held: bool
    cancel_requested: bool


def _locked(db: Database, query: Select[Any]) -> Select[Any]:
    return query if db.is_sqlite else query.with_for_update(skip_locked=True, of=Job)


def fail_dependents(session: Session, job_id: int, now: datetime) -> list[int]:
    """Fail every queued job that (transitively) waits for `job_id`; returns their ids."""
    failed: list[int] = []
    frontier = [job_id]
    while frontier:
        parent = frontier.pop()
        children = session.scalars(
            select(Job)
            .join(JobDependency, JobDependency.job_id == Job.id)
            .where(JobDependency.parent_id == parent, Job.status == JobStatus.queued)
        ).all()
        for child in children:
            child.status = JobStatus.failed
            child.error = f"parent job {parent} did not succeed"
            child.message = child.error
            child.finished_at = now
            failed.append(child.id)
            frontier.append(child.id)
    return failed


def requeue_expired(db: Database, session: Session, now: datetime) -> list[int]:
    """Put jobs whose lease expired back in the queue, or fail them once out of attempts."""
    expired = session.scalars(
        _locked(db, select(Job).where(Job.status == JobStatus.running, Job.lease_expires_at < now))
    ).all()
    for job in expired:
        lost = f"lease expired (worker {job.worker_id} stopped heartbeating) on attempt {job.attempts}"
        job.worker_id = None
        job.lease_expires_at = None
        if job.attempts >= job.max_attempts:
            job.status = JobStatus.failed
            job.error = f"{lost}; gave up after {job.attempts} of {job.max_attempts} attempts"
            job.message = job.error
            job.finished_at = now
            fail_dependents(session, job.id, now)
        elif job.cancel_requested:
            job.status = JobStatus.cancelled
            job.message = f"cancelled ({lost})"
            job.finished_at = now
            fail_dependents(session, job.id, now)
        else:
            job.status = JobStatus.queued
            job.message = f"{lost}; queued again"
    return [job.id for job in expired]


def reclaim_expired(db: Database) -> list[int]:
    """`requeue_expired` on its own: for a process that waits on jobs and would otherwise claim nothing."""
    with db.write() as session:
        return requeue_expired(db, session, utcnow())


def claim_next(
    db: Database,
    worker_id: str,
    lease_seconds: float,
    kinds: list[str] | None = None,
    job_id: int | None = None,
    offers: Iterable[str] | None = None,
) -> ClaimedJob | None:
    """Atomically take the highest-priority runnable job (all parents succeeded), or None; or just `job_id`.

    `offers`: take only a job that needs no more than these (`server.queue.offers`); None: any job.
    """
    now = utcnow()
    parent = aliased(Job)
    waiting = exists().where(
        and_(
            JobDependency.job_id == Job.id,
            JobDependency.parent_id == parent.id,
            parent.status != JobStatus.succeeded,
        )
    )
    query = select(Job).where(Job.status == JobStatus.queued, ~waiting)
    if kinds:
        query = query.where(Job.kind.in_(kinds))
    if job_id is not None:
        query = query.where(Job.id == job_id)
    if offers is not None:
        query = query.where(Job.needs.in_(offered.within(offers)))
    query = _locked(db, query.order_by(Job.priority.desc(), Job.id).limit(1))
    with db.write() as session:
        requeue_expired(db, session, now)
        job = session.scalars(query).first()
        if job is None:
            return None
        job.status = JobStatus.running
        job.attempts += 1
        job.worker_id = worker_id
        job.heartbeat_at = now
        job.lease_expires_at = now + timedelta(seconds=lease_seconds)
        job.started_at = job.started_at or now
        job.message = f"running on {worker_id} (attempt {job.attempts} of {job.max_attempts})"
        return ClaimedJob(job.id, job.kind, dict(job.config), job.attempts, job.max_attempts)


def heartbeat(
    db: Database,
    job_id: int,
    worker_id: str,
    lease_seconds: float,
    progress: float | None = None,
    message: str | None = None,
) -> Heartbeat:
    """Renew the lease (and store progress); tells whether we still hold it and whether to cancel."""
    now = utcnow()
    values: dict[str, Any] = {"heartbeat_at": now, "lease_expires_at": now + timedelta(seconds=lease_seconds)}
    if progress is not None:
        values["progress"] = max(0.0, min(1.0, progress))
    if message is not None:
        values["message"] = message
    with db.write() as session:
        row = session.execute(
            update(Job)
            .where(Job.id == job_id, Job.worker_id == worker_id, Job.status == JobStatus.running)
            .values(**values)
            .returning(Job.cancel_requested)
        ).first()
    if row is None:
        return Heartbeat(lease_held=False, cancel_requested=False)
    return Heartbeat(lease_held=True, cancel_requested=bool(row[0]))


def _owned(session: Session, job_id: int, worker_id: str) -> Job | None:
    return session.scalars(
        select(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == JobStatus.running)
    ).first()


def finish(
    db: Database,
    job_id: int,
    worker_id: str,
    status: JobStatus,
    *,
    result: dict[str, Any] | None = None,
    error: str | None = None,
    message: str = "",
) -> bool:
    """Record the outcome of a job we hold; False when the lease was lost meanwhile (someone else has it)."""
    now = utcnow()
    with db.write() as session:
        job = _owned(session, job_id, worker_id)
        if job is None:
            return False
        job.status = status
        job.result = result
        job.error = error
        job.message = message or status.value
        job.finished_at = now
        job.lease_expires_at = None
        if status is JobStatus.succeeded:
            job.progress = 1.0
        else:
            fail_dependents(session, job_id, now)
        return True


def release(db: Database, job_id: int, worker_id: str, message: str) -> bool:
    """Give a held job back to the queue without spending an attempt (worker shutting down)."""
    with db.write() as session:
        job = _owned(session, job_id, worker_id)
        if job is None:
            return False
        job.status = JobStatus.queued
        job.attempts = max(0, job.attempts - 1)
        job.worker_id = None
        job.lease_expires_at = None
        job.message = message
        return True
