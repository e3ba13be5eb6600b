"""Job, metric and artifact schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from server.db.models import JobStatus
from server.schemas.common import DbId, JsonObject, Orm, Strict, Submitted


class JobCreate(Submitted):
    kind: str = Field(min_length=1, max_length=64)
    config: JsonObject = Field(default_factory=dict)
    priority: int = Field(default=0, ge=-1000, le=1000, description="Higher runs first.")
    max_attempts: int = Field(default=3, ge=1, le=100)
    depends_on: list[DbId] = Field(default_factory=list, max_length=100, description="Parent job ids.")


class JobPublic(Orm):
    id: int
    kind: str
    config: dict[str, Any]
    status: JobStatus
    priority: int
    attempts: int
    max_attempts: int
    worker_id: str | None
    lease_expires_at: datetime | None
    heartbeat_at: datetime | None
    cancel_requested: bool
    progress: float
    message: str
    error: str | None
    result: dict[str, Any] | None
    depends_on: list[int] = Field(default_factory=list)
    started_at: datetime | None
    finished_at: datetime | None
    created_at: datetime
    updated_at: datetime


class JobKindPublic(Strict):
    name: str
    description: str
    config_schema: dict[str, Any]


class MetricPublic(Orm):
    step: int
    name: str
    value: float


class ArtifactPublic(Orm):
    id: int
    job_id: int | None
    kind: str
    path: str
    size_bytes: int
    meta: dict[str, Any] = Field(serialization_alias="metadata")
    created_at: datetime


class LineageNode(Strict):
    id: int
    kind: str
    status: JobStatus
    progress: float
    message: str


class LineageEdge(Strict):
    parent: int
    child: int
    via: str = Field(description="depends_on, config.<field> or queued (by the parent's handler).")


class JobLineage(Strict):
    """The job's ancestors and descendants."""

    job_id: int
    nodes: list[LineageNode]
    edges: list[LineageEdge]
    truncated: bool
