"""Two machines on one PostgreSQL database and one data folder: a "GPU machine" (`vmc worker --offers gpu`, the
offer declared, not detected) and a "CPU machine" (`--offers render`). Each job runs once, on a worker that offers
what it needs; a job that needs what no live worker offers waits in the queue, and the workers list says so."""

from __future__ import annotations

import signal
import subprocess
import sys
from collections.abc import Iterator

import pytest
from sqlalchemy import select, update

from server.db.engine import Database
from server.db.models import Job, JobStatus, WorkerProcess
from server.jobs.catalogue import BUILTIN
from server.schemas.jobs import JobCreate
from server.services import jobs, workers
from server.settings import Settings
from tests.conftest import worker_env
from tests.waiting import wait_for

pytestmark = pytest.mark.slow


@pytest.fixture
def machines(settings: Settings, db: Database) -> Iterator[dict[str, subprocess.Popen[bytes]]]:
    """The two workers, started as separate `vmc worker` processes (a machine each), stopped with SIGTERM."""
    procs = {
        offer: subprocess.Popen(
            [sys.executable, "-m", "server.cli", "worker", "--offers", offer],
            env=worker_env(settings),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        for offer in ("gpu", "render")
    }
    yield procs
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs.values():
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


def queue(db: Database, needs: str, count: int) -> list[int]:
    """`count` quick `count` jobs standing in for jobs that need `needs` (a claim reads only the stored needs)."""
    with db.write() as s:
        ids = [jobs.submit(s, JobCreate(kind="count", config={"steps": 1}), BUILTIN).id for _ in range(count)]
        s.execute(update(Job).where(Job.id.in_(ids)).values(needs=needs))
    return ids


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)
def test_each_job_runs_once_on_a_machine_that_offers_what_it_needs(
    db: Database, settings: Settings, machines: dict[str, subprocess.Popen[bytes]]
) -> None:
    training = queue(db, "gpu", 4)  # training asked for CUDA
    rollouts = queue(db, "render", 4)  # rollout shards, demonstrations
    anywhere = queue(db, "", 2)
    [nobody] = queue(db, "gpu,render", 1)  # neither machine offers both

    def finished() -> bool:
        with db.read() as s:
            statuses = s.scalars(select(Job.status).where(Job.id.in_(training + rollouts + anywhere))).all()
        return all(status.finished for status in statuses)

    wait_for(finished)
    with db.read() as s:
        names = {w.pid: w.name for w in s.scalars(select(WorkerProcess))}
        ran = {j.id: j for j in s.scalars(select(Job))}
    gpu_worker, render_worker = (names[machines[offer].pid] for offer in ("gpu", "render"))
    assert {ran[i].worker_id for i in training} == {gpu_worker}
    assert {ran[i].worker_id for i in rollouts} == {render_worker}
    assert {ran[i].worker_id for i in anywhere} <= {gpu_worker, render_worker}
    for job_id in training + rollouts + anywhere:
        assert ran[job_id].status is JobStatus.succeeded and ran[job_id].attempts == 1
        log = (settings.data_dir / "jobs" / str(job_id) / "log.txt").read_text()
        assert log.count("started attempt") == 1, log

    assert ran[nobody].status is JobStatus.queued and ran[nobody].attempts == 0
    with db.read() as s:
        listed = workers.list_workers(s, 0, 100, settings.worker_lease_seconds)
    assert {(w.name, tuple(w.offers), w.state) for w in listed.data} == {
        (gpu_worker, ("gpu",), "running"),
        (render_worker, ("render",), "running"),
    }
    assert "gpu declared" in next(w.device for w in listed.data if w.name == gpu_worker)
    assert [(w.needs, w.queued, w.workers) for w in listed.waiting] == [(["gpu", "render"], 1, 0)]

    for proc in machines.values():
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    with db.read() as s:
        listed = workers.list_workers(s, 0, 100, settings.worker_lease_seconds)
    assert {w.state for w in listed.data} == {"stopped"}
