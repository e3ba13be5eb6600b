"""Workers: the processes that run the queue's jobs, on this machine or others, and the jobs none of them can take."""

from __future__ import annotations

from fastapi import APIRouter

from server.api.deps import DbDep, PageDep, SettingsDep
from server.api.errors import DECLARED_QUERY_ONLY, ERROR_RESPONSES
from server.schemas.workers import WorkersPublic
from server.services import workers

router = APIRouter(prefix="/workers", tags=["workers"], responses=ERROR_RESPONSES, dependencies=DECLARED_QUERY_ONLY)


@router.get("")
def list_workers(db: DbDep, settings: SettingsDep, paging: PageDep) -> WorkersPublic:
    """Workers, the most recently heard from first: offers, host, pid, device, heartbeat, state, current job; and the
    queued jobs by kind and needs, with how many live workers could take them (0: they wait for one that offers it)."""
    with db.read() as s:
        return workers.list_workers(s, paging.offset, paging.limit, settings.worker_lease_seconds)
