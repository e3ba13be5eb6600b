"""Jobs: submit (validated by the kind's config model), list, show, cancel, metrics, artifacts.

What viewers see of a job (`to_public`) is what its work has reached (`state`: an `evaluate` job that queued its
shards is not succeeded until they and the summary are), its config as it runs (the preset's values beside the
stored nulls) and no path of the server's file system (paths inside the data folder become relative to it).
"""

from __future__ import annotations

import re
import sys
import sysconfig
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.base import utcnow
from server.db.models import Artifact, Job, JobDependency, JobStatus, Metric
from server.errors import ConflictError, InvalidInputError, NotFoundError
from server.queue import offers
from server.queue.kinds import JobCatalogue
from server.queue.leases import fail_dependents
from server.schemas.jobs import JobCreate, JobPublic, WorkPublic
from server.services.paging import page

SPAWN_FIELDS = ("shard_job_ids", "summary_job_id")  # result fields naming the jobs a handler queued
REPO_ROOT = Path(__file__).resolve().parents[2]
# An absolute path in text: "/" after a space, quote or start, then two or more components ("1/2" and URLs are
# not paths: a word character or ":" comes before their slash).
_ABSOLUTE_PATH = re.compile(r"(?<![\w.:/~-])/(?:[^\s\"'<>|:;,()\[\]{}/]+/)+[^\s\"'<>|:;,()\[\]{}/]*")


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


def spawned_ids(job: Job) -> list[int]:
    """Ids of the jobs `job`'s handler queued (named in its result)."""
    result = job.result or {}
    out: list[int] = []
    for key in SPAWN_FIELDS:
        value = result.get(key)
        values = value if isinstance(value, list) else [value]
        out += [v for v in values if isinstance(v, int) and not isinstance(v, bool)]
    return out


def work_of(session: Session, jobs: list[Job]) -> dict[int, WorkPublic]:
    """For each job of `jobs` that queued others, the state of that work."""
    spawned = {j.id: spawned_ids(j) for j in jobs}
    wanted = sorted({i for ids in spawned.values() for i in ids})
    children = {c.id: c for c in session.scalars(select(Job).where(Job.id.in_(wanted)))} if wanted else {}
    out = {}
    for job in jobs:
        mine = [children[i] for i in spawned[job.id] if i in children]
        if mine:
            out[job.id] = _work([c.id for c in mine], [c.status for c in mine], [c.progress for c in mine])
    return out


def _work(job_ids: list[int], statuses: list[JobStatus], progress: list[float]) -> WorkPublic:
    counts = Counter(s.value for s in statuses)
    if counts["failed"]:
        status = JobStatus.failed
    elif counts["cancelled"]:
        status = JobStatus.cancelled
    elif counts["succeeded"] == len(statuses):
        status = JobStatus.succeeded
    elif counts["queued"] == len(statuses):
        status = JobStatus.queued
    else:
        status = JobStatus.running  # some done or running, the rest waiting for them
    words = [f"{counts['succeeded']}/{len(statuses)} done"]
    words += [f"{counts[s]} {s}" for s in ("running", "queued", "failed", "cancelled") if counts[s]]
    return WorkPublic(
        status=status,
        progress=sum(progress) / len(progress),
        summary=", ".join(words),
        job_ids=job_ids,
        counts=dict(counts),
    )


def state_of(job: Job, work: WorkPublic | None) -> JobStatus:
    """What `job`'s work has reached: its own status until it has done its part, then that of the jobs it queued."""
    return work.status if work is not None and job.status is JobStatus.succeeded else job.status


def preset_view(
    catalogue: JobCatalogue, kind: str, config: dict[str, Any]
) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """For a kind whose config has presets (`resolve()`): the config as it runs, and what the preset gives each
    field it decides (a nested config's fields by dotted name, `representation.eta`). (None, {}) for other kinds,
    or a stored config the current model no longer reads."""
    try:
        model = catalogue.get(kind).config_model.model_validate(config)
    except (InvalidInputError, ValidationError):
        return None, {}
    if not callable(getattr(model, "resolve", None)):
        return None, {}
    resolved: BaseModel = model.resolve()
    preset: dict[str, Any] = {}
    for name, info in type(model).model_fields.items():
        value = getattr(model, name)
        if isinstance(value, BaseModel):  # a nested config (the representation): the preset may decide its fields
            for inner, inner_info in type(value).model_fields.items():
                if inner_info.default is None:
                    unset = {name: value.model_copy(update={inner: None})}
                    preset[f"{name}.{inner}"] = _preset_value(model, unset, name, inner)
        elif info.default is None:  # a field with a value of its own: no preset decides it
            preset[name] = _preset_value(model, {name: None}, name)
    return resolved.model_dump(mode="json"), {k: v for k, v in preset.items() if v is not None}


def _preset_value(model: Any, unset: dict[str, Any], name: str, inner: str | None = None) -> Any:
    """What resolve() gives field `name` (or its field `inner`) when `unset` leaves it null, the others as they
    are; None where the preset does not decide it."""
    try:
        base = model.model_copy(update=unset).resolve()
    except Exception:  # a field resolve() cannot do without is not one the preset decides
        return None
    if inner is not None:
        base, name = getattr(base, name), inner
    return base.model_dump(mode="json", include={name})[name]


def server_roots(data_dir: Path) -> list[str]:
    """The folders a server path may start with, longest first: the data folder (a path inside it becomes what
    artifact `path`s are: relative to it), Python's library folders and the code's own folder."""
    roots = [data_dir.resolve(), REPO_ROOT, Path(sys.prefix).resolve()]
    roots += [Path(sysconfig.get_paths()[name]).resolve() for name in ("purelib", "platlib", "stdlib")]
    return sorted({str(p).rstrip("/") + "/" for p in roots if str(p) != "/"}, key=len, reverse=True)


def hide_server_paths(value: Any, roots: list[str]) -> Any:
    """`value` (JSON or text) with every absolute path made relative to the longest root it is under
    (`server_roots`), else cut to its file name: viewers of the API see no layout of the server's file system."""
    if isinstance(value, str):
        return _ABSOLUTE_PATH.sub(lambda m: _relative(m.group(0), roots), value)
    if isinstance(value, dict):
        return {k: hide_server_paths(v, roots) for k, v in value.items()}
    if isinstance(value, list):
        return [hide_server_paths(v, roots) for v in value]
    return value


def _relative(path: str, roots: list[str]) -> str:
    for root in roots:
        if path.startswith(root):
            return path[len(root) :]
    return path.rstrip("/").rsplit("/", 1)[-1]


def to_public(
    session: Session, jobs: list[Job], data_dir: Path | None = None, *, presets: JobCatalogue | None = None
) -> list[JobPublic]:
    """Public views of `jobs`: parent ids, the state of their work; with `presets`, the catalogue (one job's
    page), the config as it runs; with `data_dir` (the API) server paths in config, result, message and error hidden
    (`hide_server_paths`)."""
    parents = parents_of(session, [j.id for j in jobs])
    work = work_of(session, jobs)
    roots = server_roots(data_dir) if data_dir is not None else None
    out = []
    for job in jobs:
        public = JobPublic.model_validate(job)
        resolved, preset = preset_view(presets, job.kind, job.config) if presets else (None, {})
        mine = work.get(job.id)
        update: dict[str, Any] = {
            "depends_on": parents.get(job.id, []),
            "work": mine,
            "state": state_of(job, mine),
            "resolved_config": resolved,
            "preset_values": preset,
        }
        if roots is not None:
            for name in ("config", "result", "message", "error", "resolved_config"):
                update[name] = hide_server_paths(update.get(name, getattr(public, name)), roots)
        out.append(public.model_copy(update=update))
    return out


def submit(session: Session, body: JobCreate, catalogue: JobCatalogue) -> Job:
    """Validate and queue a job of one of `catalogue`'s kinds; its stored config is the resolved one (every default
    filled in), and it waits for a worker that offers what the kind needs with that config (`needs`)."""
    kind = catalogue.get(body.kind)
    config = kind.validate_config(body.config)
    parent_ids = sorted(set(body.depends_on))
    for index, parent_id in enumerate(parent_ids):
        parent = session.get(Job, parent_id)
        if parent is None:
            raise InvalidInputError(f"depends_on.{index}", f"no job with id {parent_id}")
        if parent.status in (JobStatus.failed, JobStatus.cancelled):
            raise ConflictError(f"parent job {parent_id} is {parent.status.value}; it will never succeed")
    stored = config.model_dump(mode="json")
    needs = kind.needs_of(stored)
    job = Job(
        kind=body.kind,
        config=stored,
        needs=offers.text(needs),
        priority=body.priority,
        max_attempts=body.max_attempts,
        message=f"queued for a worker that offers {' and '.join(needs)}" if needs else "queued",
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
