"""`GET /api/v1/health`: the app is up and its database answers."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from sqlalchemy import func, select

from server.api.deps import DbDep, SettingsDep
from server.db.models import Job

router = APIRouter(tags=["health"])


@router.get("/health")
def health(db: DbDep, settings: SettingsDep, request: Request) -> dict[str, Any]:
    """Status, database dialect, job counts by status, and where the viser teleop app is (null: not started)."""
    with db.read() as session:
        counts = dict(
            (status, n) for status, n in session.execute(select(Job.status, func.count()).group_by(Job.status)).all()
        )
    return {
        "status": "ok",
        "database": db.engine.dialect.name,
        "jobs": {str(k): v for k, v in counts.items()},
        "viser_url": viser_url(settings.viser_port, request),
    }


def viser_url(port: int, request: Request) -> str | None:
    """The viser app's address as this client reaches the API (same host name, the viser port)."""
    if not port:
        return None
    host = request.url.hostname or "127.0.0.1"
    if ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{port}/"  # viser serves plain HTTP
