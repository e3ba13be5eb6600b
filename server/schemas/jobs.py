"""Job, metric and artifact schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from server.db.models import JobStatus
from server.schemas.common import DbId, JsonObject, Names, Orm, Strict, Submitted


class JobCreate(Submitted):
    kind: str = Field(min_length=1, max_length=64)
    config: JsonObject = Field(default_factory=dict)
    priority: int = Field(default=0, ge=-1000, le=1000, description="Higher runs first.")
    max_attempts: int = Field(default=3, ge=1, le=100)
    depends_on: list[DbId] = Field(default_factory=list, max_length=100, description="Parent job ids.")


class WorkPublic(Strict):
    """The jobs a job queued while it ran (an `evaluate` job's shards and summary) and how far they are."""

    status: JobStatus = Field(
        description="succeeded once every queued job has; failed or cancelled if one was; queued while all wait."
    )
    progress: float = Field(description="Mean progress of the queued jobs, 0..1.")
    summary: str = Field(description='In words, e.g. "1/3 done, 1 running, 1 queued".')
    job_ids: list[int]
    counts: dict[str, int] = Field(description="How many of the queued jobs are in each status.")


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
    state: JobStatus | None = Field(
        default=None,
        description="What the job's work has reached: its status, or for a job that queued others (`evaluate`) "
        "the status of that work (`work`): an evaluation is succeeded only once its summary is.",
    )
    work: WorkPublic | None = Field(default=None, description="The jobs it queued, when it queued any.")
    resolved_config: dict[str, Any] | None = Field(
        default=None,
        description="For kinds with presets, in one job's answer (not in lists): the config as it runs, the "
        "preset's values in place of nulls (the stored `config` is unchanged).",
    )
    preset_values: dict[str, Any] = Field(
        default_factory=dict, description="What the preset gives each field it decides (compare with the config)."
    )
    needs: Names = Field(
        default_factory=list,
        description="What it needs of its worker (gpu, render): only a worker offering it claims it.",
    )
    device: str | None = Field(
        default=None, description="Where the job ran its networks (cpu, cuda:0); null for kinds that run none."
    )
    device_name: str | None = Field(
        default=None, description='What that device is: the GPU ("NVIDIA H100 80GB HBM3") or the processor.'
    )
    started_at: datetime | None
    finished_at: datetime | None
    created_at: datetime
    updated_at: datetime


class JobKindPublic(Strict):
    name: str
    description: str
    config_schema: dict[str, Any]
    result_schema: dict[str, Any] = Field(description="JSON schema of the result a succeeded job of this kind holds.")


class MetricPublic(Orm):
    step: int
    name: str
    value: float


class MetricNamePublic(Strict):
    name: str
    count: int = Field(description="Rows stored for this name over the whole run.")
    first_step: int
    last_step: int


class MetricSeriesPublic(Strict):
    """One metric over the whole run, in at most `points` points: per bucket of steps its first, lowest, highest
    and last point, so spikes stay visible and the curve ends at the last step."""

    name: str
    count: int = Field(description="Rows stored for this name (the whole run); more than `steps` when downsampled.")
    first_step: int | None
    last_step: int | None
    downsampled: bool
    steps: list[int]
    values: list[float]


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
    state: JobStatus = Field(description="As `JobPublic.state`: the status of the work the job started.")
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
