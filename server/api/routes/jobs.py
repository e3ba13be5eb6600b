"""Job routes: submit, list, show, cancel, metrics, artifacts, log, lineage, and the registered kinds."""

from __future__ import annotations

from fastapi import APIRouter, Response, status
from fastapi.responses import PlainTextResponse

from server.api.deps import DbDep, Id, NameQuery, PageDep, SettingsDep
from server.api.errors import DECLARED_QUERY_ONLY, ERROR_RESPONSES
from server.db.models import JobStatus
from server.queue.registry import all_kinds
from server.schemas.common import Page
from server.schemas.jobs import ArtifactPublic, JobCreate, JobKindPublic, JobLineage, JobPublic, MetricPublic
from server.services import job_lineage, jobs

router = APIRouter(tags=["jobs"], responses=ERROR_RESPONSES, dependencies=DECLARED_QUERY_ONLY)


@router.get("/job-kinds")
def list_job_kinds() -> list[JobKindPublic]:
    """Every job kind with the JSON schema of its config (forms are built from it)."""
    return [
        JobKindPublic(name=k.name, description=k.description, config_schema=k.config_model.model_json_schema())
        for k in all_kinds()
    ]


@router.get("/jobs")
def list_jobs(
    db: DbDep, paging: PageDep, kind: NameQuery | None = None, status: JobStatus | None = None
) -> Page[JobPublic]:
    with db.read() as s:
        rows, count = jobs.list_jobs(s, paging.offset, paging.limit, kind=kind, status=status)
        return Page(data=jobs.to_public(s, rows), count=count)


@router.post("/jobs", status_code=status.HTTP_201_CREATED)
def submit_job(db: DbDep, body: JobCreate) -> JobPublic:
    with db.write() as s:
        return jobs.to_public(s, [jobs.submit(s, body)])[0]


@router.get("/jobs/{job_id}")
def get_job(db: DbDep, job_id: Id) -> JobPublic:
    with db.read() as s:
        return jobs.to_public(s, [jobs.get(s, job_id)])[0]


@router.post("/jobs/{job_id}/cancel")
def cancel_job(db: DbDep, job_id: Id) -> JobPublic:
    with db.write() as s:
        return jobs.to_public(s, [jobs.cancel(s, job_id)])[0]


@router.get("/jobs/{job_id}/metrics")
def job_metrics(db: DbDep, job_id: Id, paging: PageDep, name: NameQuery | None = None) -> Page[MetricPublic]:
    with db.read() as s:
        rows, count = jobs.metrics(s, job_id, name, paging.offset, paging.limit)
        return Page(data=[MetricPublic.model_validate(m) for m in rows], count=count)


@router.get("/jobs/{job_id}/artifacts")
def job_artifacts(db: DbDep, job_id: Id, paging: PageDep) -> Page[ArtifactPublic]:
    with db.read() as s:
        rows, count = jobs.artifacts(s, job_id, paging.offset, paging.limit)
        return Page(data=[ArtifactPublic.model_validate(a) for a in rows], count=count)


@router.get(
    "/jobs/{job_id}/log",
    response_class=Response,  # errors stay JSON, as documented
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
)
def job_log(db: DbDep, settings: SettingsDep, job_id: Id) -> Response:
    """The job's log text (empty before it first ran)."""
    with db.read() as s:
        jobs.get(s, job_id)
    path = settings.data_dir / "jobs" / str(job_id) / "log.txt"
    return PlainTextResponse(path.read_text(encoding="utf-8", errors="replace") if path.exists() else "")


@router.get("/jobs/{job_id}/lineage")
def lineage(db: DbDep, job_id: Id) -> JobLineage:
    """The jobs this one came from and the jobs that came from it."""
    with db.read() as s:
        return JobLineage.model_validate(job_lineage.lineage(s, job_id))
