"""`GET /api/v1/health`: the app is up and its database answers."""

from __future__ import annotations

from fastapi import APIRouter, Request
from sqlalchemy import func, select

from server.api.deps import DbDep, SettingsDep
from server.api.errors import DECLARED_QUERY_ONLY, ERROR_RESPONSES
from server.db.models import Job
from server.schemas.health import HealthPublic, ViserHealth
from server.viser_app.process import supervised_viser

router = APIRouter(tags=["health"], responses=ERROR_RESPONSES, dependencies=DECLARED_QUERY_ONLY)


@router.get("/health")
def health(db: DbDep, settings: SettingsDep, request: Request) -> HealthPublic:
    """Status, database dialect, job counts by status, and the viser app: its address (null: none or down), state."""
    with db.read() as session:
        counts = dict(
            (status, n) for status, n in session.execute(select(Job.status, func.count()).group_by(Job.status)).all()
        )
    viser = viser_health(settings.viser_port)
    up = viser.status in ("running", "not_supervised")
    return HealthPublic(
        status="ok",
        database=db.engine.dialect.name,
        jobs={str(k): v for k, v in counts.items()},
        viser_url=viser_url(settings.viser_port, request) if up else None,
        viser=viser,
    )


def viser_health(port: int) -> ViserHealth:
    """The supervised viser child's state; `not_supervised` when this process did not start one (`vmc viser`)."""
    if not port:
        return ViserHealth(status="off")
    state = supervised_viser()
    if state is None:
        return ViserHealth(status="not_supervised")
    return ViserHealth(status=state.status, error=state.error, restarts=state.restarts, robot_fault=state.robot_fault)


def viser_url(port: int, request: Request) -> str | None:
    """The viser app's address as this client reaches the API (same host name, the viser port)."""
    if not port:
        return None
    host = request.url.hostname or "127.0.0.1"
    if ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{port}/"  # viser serves plain HTTP
