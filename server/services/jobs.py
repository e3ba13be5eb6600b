"""Jobs: submit (validated by the kind's config model), list, show, cancel, metrics, artifacts."""

from __future__ import annotations

from collections import defaultdict

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.base import utcnow
from server.db.models import Artifact, Job, JobDependency, JobStatus, Metric
from server.errors import ConflictError, InvalidInputError, NotFoundError
from server.queue.leases import fail_dependents
from server.queue.registry import get_kind
from server.schemas.jobs import JobCreate, JobPublic
from server.services.paging import page


def get(session: Session, job_id: int) -> Job:
    job = session.get(Job, job_id)
    if job is None:
        raise NotFoundError("job", job_id)
    return job


def parents_of(session: Session, job_ids: list[int]) -> dict[int, list[int]]:
    """Parent ids of each job in `job_ids`."""
    parents: dict[int, list[int]] = defaultdict(list)
    if job_ids:
        rows = session.execute(
            select(JobDependency.job_id, JobDependency.parent_id)
            .where(JobDependency.job_id.in_(job_ids))
            .order_by(JobDependency.parent_id)
        )
        for job_id, parent_id in rows:
            parents[job_id].append(parent_id)
    return parents


def to_public(session: Session, jobs: list[Job]) -> list[JobPublic]:
    """Public views of `jobs` with their parent ids."""
    parents = parents_of(session, [j.id for j in jobs])
    return [JobPublic.model_validate(j).model_copy(update={"depends_on": parents.get(j.id, [])}) for j in jobs]


def submit(session: Session, body: JobCreate) -> Job:
    """Validate and queue a job; its stored config is the resolved one (every default filled in)."""
    kind = get_kind(body.kind)
    config = kind.validate_config(body.config)
    parent_ids = sorted(set(body.depends_on))
    for index, parent_id in enumerate(parent_ids):
        parent = session.get(Job, parent_id)
        if parent is None:
            raise InvalidInputError(f"depends_on.{index}", f"no job with id {parent_id}")
        if parent.status in (JobStatus.failed, JobStatus.cancelled):
            raise ConflictError(f"parent job {parent_id} is {parent.status.value}; it will never succeed")
    job = Job(
        kind=body.kind,
        config=config.model_dump(mode="json"),
        priority=body.priority,
        max_attempts=body.max_attempts,
        message="queued",
    )
    session.add(job)
    session.flush()
    session.add_all(JobDependency(job_id=job.id, parent_id=p) for p in parent_ids)
    session.flush()
    return job


def list_jobs(
    session: Session, offset: int, limit: int, *, kind: str | None = None, status: JobStatus | None = None
) -> tuple[list[Job], int]:
    query = select(Job)
    if kind is not None:
        query = query.where(Job.kind == kind)
    if status is not None:
        query = query.where(Job.status == status)
    return page(session, query, offset, limit, Job.id.desc())


def cancel(session: Session, job_id: int) -> Job:
    """Cancel a queued job now, or ask a running one to stop at its next heartbeat."""
    job = get(session, job_id)
    if job.status.finished:
        raise ConflictError(f"job {job_id} is already {job.status.value}")
    if job.status is JobStatus.queued:
        now = utcnow()
        job.status = JobStatus.cancelled
        job.message = "cancelled before it started"
        job.finished_at = now
        fail_dependents(session, job_id, now)
    else:
        job.cancel_requested = True
        job.message = "cancellation requested"
    session.flush()
    return job


def metrics(session: Session, job_id: int, name: str | None, offset: int, limit: int) -> tuple[list[Metric], int]:
    get(session, job_id)
    query = select(Metric).where(Metric.job_id == job_id)
    if name is not None:
        query = query.where(Metric.name == name)
    return page(session, query, offset, limit, Metric.name, Metric.step, Metric.id)


def artifacts(session: Session, job_id: int, offset: int, limit: int) -> tuple[list[Artifact], int]:
    get(session, job_id)
    return page(session, select(Artifact).where(Artifact.job_id == job_id), offset, limit, Artifact.id)
