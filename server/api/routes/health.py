"""`GET /api/v1/health`: the app is up and its database answers."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from sqlalchemy import func, select

from server.api.deps import DbDep
from server.db.models import Job

router = APIRouter(tags=["health"])


@router.get("/health")
def health(db: DbDep) -> dict[str, Any]:
    """Status, database dialect and job counts by status."""
    with db.read() as session:
        counts = dict(
            (status, n) for status, n in session.execute(select(Job.status, func.count()).group_by(Job.status)).all()
        )
    return {
        "status": "ok",
        "database": db.engine.dialect.name,
        "jobs": {str(k): v for k, v in counts.items()},
    }
