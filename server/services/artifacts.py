"""Artifacts: the one place their rows are made, lookup, and safe resolution of their files inside the data folder."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.models import Artifact, Job, JobStatus
from server.errors import InvalidInputError, NotFoundError


def register(
    session: Session,
    data_dir: Path,
    path: Path,
    kind: str,
    *,
    job_id: int | None = None,
    meta: dict[str, Any] | None = None,
) -> Artifact:
    """The row of the file at `path` (inside `data_dir`, stored relative to it), made or brought up to date.

    A job registering the same file again (a resumed job repeating its last steps) updates that file's row, so a
    file is one artifact of its job; files of no job always get a new row.
    """
    root = data_dir.resolve()
    resolved = path.resolve()
    if not resolved.is_relative_to(root):
        raise ValueError(f"artifact {path} is outside the data folder {root}")
    rel = str(resolved.relative_to(root))
    artifact = None
    if job_id is not None:
        artifact = session.scalars(
            select(Artifact).where(Artifact.job_id == job_id, Artifact.path == rel).order_by(Artifact.id)
        ).first()
    if artifact is None:
        artifact = Artifact(job_id=job_id, path=rel)
        session.add(artifact)
    artifact.kind = kind
    artifact.size_bytes = resolved.stat().st_size
    artifact.meta = meta or {}
    session.flush()
    return artifact


def get(session: Session, artifact_id: int) -> Artifact:
    artifact = session.get(Artifact, artifact_id)
    if artifact is None:
        raise NotFoundError("artifact", artifact_id)
    return artifact


def resolve_file(data_dir: Path, relative: str) -> Path:
    """The file at `relative` under `data_dir`; anything that would escape the folder is "not found"."""
    root = data_dir.resolve()
    path = (root / relative).resolve()
    if not path.is_relative_to(root) or not path.is_file():
        raise NotFoundError("file", repr(relative))
    return path


def job_artifact(session: Session, data_dir: Path, job_id: int, kind: str, field: str) -> tuple[Artifact, Path]:
    """The newest artifact of `kind` made by job `job_id`, and its file; errors name the config `field`."""
    job = session.get(Job, job_id)
    if job is None:
        raise InvalidInputError(field, f"no job with id {job_id}")
    artifact = session.scalars(
        select(Artifact).where(Artifact.job_id == job_id, Artifact.kind == kind).order_by(Artifact.id.desc())
    ).first()
    if artifact is None:
        raise InvalidInputError(field, f"job {job_id} ({job.kind}, {job.status.value}) has no {kind} artifact")
    try:
        return artifact, resolve_file(data_dir, artifact.path)
    except NotFoundError:
        raise InvalidInputError(field, f"the {kind} file of job {job_id} is missing: {artifact.path}") from None


def newest_job_artifact(
    session: Session, data_dir: Path, job_kind: str, task: str, kind: str, field: str
) -> tuple[Artifact, Path]:
    """The newest artifact of `kind` from a succeeded `job_kind` job on `task`."""
    jobs = session.scalars(
        select(Job).where(Job.kind == job_kind, Job.status == JobStatus.succeeded).order_by(Job.id.desc())
    )
    for job in jobs:
        if job.config.get("task") == task:
            return job_artifact(session, data_dir, job.id, kind, field)
    raise InvalidInputError(field, f"no succeeded {job_kind} job for task {task!r}; run one or name a job id")
