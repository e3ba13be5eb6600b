"""Benchmark runs: the figures `vmc bench` printed, for the dashboard's benchmark page."""

from __future__ import annotations

from fastapi import APIRouter

from server.api.deps import DbDep, NameQuery, PageDep
from server.api.errors import DECLARED_QUERY_ONLY, ERROR_RESPONSES
from server.schemas.bench import BenchRunPublic
from server.schemas.common import Page
from server.services import bench_runs

router = APIRouter(
    prefix="/bench-runs", tags=["benchmarks"], responses=ERROR_RESPONSES, dependencies=DECLARED_QUERY_ONLY
)


@router.get("")
def list_bench_runs(db: DbDep, paging: PageDep, name: NameQuery | None = None) -> Page[BenchRunPublic]:
    """Runs newest first, optionally of one benchmark."""
    with db.read() as s:
        rows, count = bench_runs.list_runs(s, paging.offset, paging.limit, name=name)
        data = [BenchRunPublic.model_validate(r) for r in rows]
        return Page(data=data, count=count)
