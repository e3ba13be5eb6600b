"""Job routes: submit, list, show, cancel, metrics (rows, names, series for charts), artifacts, log, lineage, and
the registered kinds."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response, status
from fastapi.responses import PlainTextResponse

from server.api.deps import CatalogueDep, DbDep, Id, NameQuery, PageDep, SettingsDep
from server.api.errors import DECLARED_QUERY_ONLY, ERROR_RESPONSES
from server.db.models import JobStatus
from server.schemas.common import Page
from server.schemas.jobs import (
    ArtifactPublic,
    JobCreate,
    JobKindPublic,
    JobLineage,
    JobPublic,
    MetricNamePublic,
    MetricPublic,
    MetricSeriesPublic,
)
from server.services import job_lineage, jobs, metrics

router = APIRouter(tags=["jobs"], responses=ERROR_RESPONSES, dependencies=DECLARED_QUERY_ONLY)
MAX_PLOT_POINTS = 20_000


@router.get("/job-kinds")
def list_job_kinds(catalogue: CatalogueDep) -> list[JobKindPublic]:
    """Every job kind with the JSON schemas of its config (forms are built from it) and of its result."""
    return [
        JobKindPublic(
            name=k.name,
            description=k.description,
            config_schema=k.config_model.model_json_schema(),
            result_schema=k.result_model.model_json_schema(),
        )
        for k in catalogue.kinds
    ]


@router.get("/jobs")
def list_jobs(
    db: DbDep,
    settings: SettingsDep,
    paging: PageDep,
    kind: NameQuery | None = None,
    status: Annotated[JobStatus | None, Query(description="The job's own status (not its work's `state`).")] = None,
) -> Page[JobPublic]:
    with db.read() as s:
        rows, count = jobs.list_jobs(s, paging.offset, paging.limit, kind=kind, status=status)
        return Page(data=jobs.to_public(s, rows, settings.data_dir), count=count)


@router.post("/jobs", status_code=status.HTTP_201_CREATED)
def submit_job(db: DbDep, settings: SettingsDep, catalogue: CatalogueDep, body: JobCreate) -> JobPublic:
    with db.write() as s:
        return jobs.to_public(s, [jobs.submit(s, body, catalogue)], settings.data_dir, presets=catalogue)[0]


@router.get("/jobs/{job_id}")
def get_job(db: DbDep, settings: SettingsDep, catalogue: CatalogueDep, job_id: Id) -> JobPublic:
    with db.read() as s:
        return jobs.to_public(s, [jobs.get(s, job_id)], settings.data_dir, presets=catalogue)[0]


@router.post("/jobs/{job_id}/cancel")
def cancel_job(db: DbDep, settings: SettingsDep, catalogue: CatalogueDep, job_id: Id) -> JobPublic:
    with db.write() as s:
        return jobs.to_public(s, [jobs.cancel(s, job_id)], settings.data_dir, presets=catalogue)[0]


@router.get("/jobs/{job_id}/metrics")
def job_metrics(db: DbDep, job_id: Id, paging: PageDep, name: NameQuery | None = None) -> Page[MetricPublic]:
    """Stored metric rows, a page at a time (charts use `/metrics/series`: the whole run in one answer)."""
    with db.read() as s:
        rows, count = jobs.metrics(s, job_id, name, paging.offset, paging.limit)
        return Page(data=[MetricPublic.model_validate(m) for m in rows], count=count)


@router.get("/jobs/{job_id}/metrics/names")
def job_metric_names(db: DbDep, job_id: Id, paging: PageDep) -> Page[MetricNamePublic]:
    """The names the job reported, each with its row count and first and last step."""
    with db.read() as s:
        rows, count = metrics.names(s, job_id, paging.offset, paging.limit)
        return Page(data=[MetricNamePublic.model_validate(r) for r in rows], count=count)


@router.get("/jobs/{job_id}/metrics/series")
def job_metric_series(
    db: DbDep,
    job_id: Id,
    name: NameQuery,
    points: Annotated[
        int, Query(ge=4, le=MAX_PLOT_POINTS, description="At most this many points (about 4 per pixel column).")
    ] = 1000,
) -> MetricSeriesPublic:
    """Metric `name` over the whole run, downsampled on the server to at most `points` points that keep each
    bucket's first, lowest, highest and last value (spikes stay visible, the curve ends at the last step)."""
    with db.read() as s:
        found = metrics.series(s, job_id, name, points)
    return MetricSeriesPublic.model_validate(found, from_attributes=True)


@router.get("/jobs/{job_id}/artifacts")
def job_artifacts(db: DbDep, settings: SettingsDep, job_id: Id, paging: PageDep) -> Page[ArtifactPublic]:
    roots = jobs.server_roots(settings.data_dir)
    with db.read() as s:
        rows, count = jobs.artifacts(s, job_id, paging.offset, paging.limit)
        public = [ArtifactPublic.model_validate(a) for a in rows]
    return Page(
        data=[a.model_copy(update={"meta": jobs.hide_server_paths(a.meta, roots)}) for a in public], count=count
    )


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
    text = path.read_text(encoding="utf-8", errors="replace") if path.exists() else ""
    return PlainTextResponse(jobs.hide_server_paths(text, jobs.server_roots(settings.data_dir)))


@router.get("/jobs/{job_id}/lineage")
def lineage(db: DbDep, job_id: Id) -> JobLineage:
    """The jobs this one came from and the jobs that came from it."""
    with db.read() as s:
        return JobLineage.model_validate(job_lineage.lineage(s, job_id))
