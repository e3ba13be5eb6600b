"""A worker hands the memory a finished job freed back to the machine, where the next job's memory preflight (on
this worker or another) finds it free."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict

from server.db.engine import Database
from server.jobs.catalogue import BUILTIN
from server.queue.context import JobContext
from server.queue.kinds import JobCatalogue, JobKind, JobResult
from server.queue.memory import resident_bytes
from server.queue.worker import Worker
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.settings import Settings

MiB = 1 << 20
FRAMES = 1200  # 384 KB each (a 320 x 240 frame of five bytes a pixel): 450 MB in all
SURVIVORS: list[np.ndarray] = []  # what a cache keeps after the job: every 50th frame, scattered through the heap


class LoadConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Loaded(JobResult):
    held_bytes: int


def load_frames(_config: LoadConfig, _ctx: JobContext) -> Loaded:
    """Hold frames as a training job does, keep a few, free the rest."""
    np.ones(16 * MiB, np.uint8)  # a large buffer freed: glibc's mmap threshold rises, frames come from the heap
    frames = [np.ones((240, 320, 5), np.uint8) for _ in range(FRAMES)]
    SURVIVORS.extend(frames[::50])
    held = resident_bytes()
    del frames
    return Loaded(held_bytes=held)


LOAD = JobKind("load_frames", LoadConfig, Loaded, load_frames, "Holds and frees camera frames.")
CATALOGUE = JobCatalogue([*BUILTIN.kinds, LOAD])


def test_memory_a_finished_job_freed_is_back_to_the_machine(settings: Settings, db: Database) -> None:
    with db.write() as s:
        job_id = jobs.submit(s, JobCreate(kind="load_frames"), CATALOGUE).id
    before = resident_bytes()
    assert Worker(settings, db, CATALOGUE).run_one(job_id)
    with db.read() as s:
        job = jobs.get(s, job_id)
        assert job.status == "succeeded", job.error
        held = Loaded.model_validate(job.result).held_bytes
    after = resident_bytes()
    assert held - before > 400 * MiB  # the job did hold its frames
    assert after - before < 100 * MiB, f"{(after - before) / MiB:.0f} MB still resident after the job"
    SURVIVORS.clear()
