"""What `GET /api/v1/workers` answers: the worker processes, and the queued jobs by what they need."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import Field

from server.schemas.common import Names, Orm, Strict

WorkerState = Literal["running", "lost", "stopped"]


class WorkerPublic(Orm):
    id: int
    name: str = Field(description="The worker's id, as jobs name it in `worker_id`: host:pid:random.")
    host: str
    pid: int
    offers: Names = Field(description="What it offers: gpu, render; it claims only jobs that need no more.")
    kinds: Names | None = Field(description="The only job kinds it claims (`vmc worker --kind`); null: any.")
    device: str = Field(description="Where its networks run by default (VMC_DEVICE on its machine).")
    state: WorkerState = Field(
        default="running",
        description="running (heard from within a lease), lost (it stopped heartbeating without saying so: "
        "killed, or its machine is gone) or stopped (it exited)",
    )
    job_id: int | None = Field(default=None, description="The job it runs now.")
    started_at: datetime
    heartbeat_at: datetime
    stopped_at: datetime | None


class WaitingJobsPublic(Strict):
    """Queued jobs of one kind with the same needs, and how many live workers could take them."""

    kind: str
    needs: list[str] = Field(description="What their worker must offer.")
    queued: int
    oldest_job_id: int
    workers: int = Field(description="Live workers that offer these needs and claim this kind; 0: the jobs wait.")


class WorkersPublic(Strict):
    data: list[WorkerPublic] = Field(description="Workers, the most recently heard from first.")
    count: int
    waiting: list[WaitingJobsPublic] = Field(description="Queued jobs grouped by kind and needs.")
