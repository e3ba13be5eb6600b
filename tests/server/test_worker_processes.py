"""Real worker processes: exactly-once under contention, SIGKILL recovery with resume, SIGTERM release."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator

import pytest
from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Job, JobStatus
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.settings import Settings
from tests.conftest import worker_env

pytestmark = pytest.mark.slow


class Workers:
    """Start and stop `vmc worker` subprocesses for one test."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, *extra: str) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "worker", *extra],
            env=worker_env(self.settings),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        self.procs.append(proc)
        return proc

    def stop_all(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.fixture
def workers(settings: Settings, db: Database) -> Iterator[Workers]:
    pool = Workers(settings)
    yield pool
    pool.stop_all()


def submit(db: Database, count: int = 1, **body: object) -> list[int]:
    with db.write() as s:
        return [jobs.submit(s, JobCreate(kind="count", **body)).id for _ in range(count)]


def get(db: Database, job_id: int) -> Job:
    with db.read() as s:
        return jobs.get(s, job_id)


def wait_until(predicate: object, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.1)
    raise AssertionError("condition not reached in time")


def test_four_workers_run_two_hundred_jobs_exactly_once(db: Database, settings: Settings, workers: Workers) -> None:
    ids = submit(db, 200, config={"steps": 1})
    for _ in range(4):
        workers.start()

    def all_done() -> bool:
        with db.read() as s:
            statuses = s.scalars(select(Job.status).where(Job.id.in_(ids))).all()
        return all(st.finished for st in statuses)

    wait_until(all_done, timeout_s=300)
    with db.read() as s:
        rows = s.scalars(select(Job).where(Job.id.in_(ids))).all()
    assert Counter(r.status for r in rows) == {JobStatus.succeeded: 200}
    assert all(r.attempts == 1 for r in rows)
    for job_id in ids:
        log = (settings.data_dir / "jobs" / str(job_id) / "log.txt").read_text()
        assert log.count("started attempt") == 1, log
        assert log.count("succeeded") == 1, log
    assert len({r.worker_id for r in rows}) >= 2  # the work was really shared


def test_sigkilled_worker_job_is_finished_by_another_from_its_checkpoint(
    db: Database, settings: Settings, workers: Workers
) -> None:
    [job_id] = submit(db, config={"steps": 40, "step_seconds": 0.1}, max_attempts=3)
    victim = workers.start()
    wait_until(lambda: get(db, job_id).progress >= 0.25)
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=10)
    assert get(db, job_id).status is JobStatus.running  # nobody knows yet: the lease has to expire
    workers.start()
    wait_until(lambda: get(db, job_id).status.finished)
    job = get(db, job_id)
    assert job.status is JobStatus.succeeded
    assert job.attempts == 2
    assert job.result is not None and job.result["resumed_from"] >= 10
    log = (settings.data_dir / "jobs" / str(job_id) / "log.txt").read_text()
    assert "resuming from checkpoint" in log


def test_sigterm_releases_the_job_and_another_worker_resumes_it(
    db: Database, settings: Settings, workers: Workers
) -> None:
    [job_id] = submit(db, config={"steps": 40, "step_seconds": 0.1, "checkpoint_every": 1000})
    first = workers.start()
    wait_until(lambda: get(db, job_id).progress >= 0.2)
    first.send_signal(signal.SIGTERM)
    assert first.wait(timeout=30) == 0
    job = get(db, job_id)
    assert job.status is JobStatus.queued and job.attempts == 0
    workers.start()
    wait_until(lambda: get(db, job_id).status.finished)
    job = get(db, job_id)
    assert job.status is JobStatus.succeeded and job.attempts == 1
    assert job.result is not None and job.result["resumed_from"] >= 8


def test_cancelling_a_running_job_in_a_worker_process(db: Database, workers: Workers) -> None:
    [long_job] = submit(db, config={"steps": 100000, "step_seconds": 0.01})
    workers.start()
    wait_until(lambda: get(db, long_job).status is JobStatus.running)
    with db.write() as s:
        jobs.cancel(s, long_job)
    wait_until(lambda: get(db, long_job).status.finished, timeout_s=60)
    assert get(db, long_job).status is JobStatus.cancelled
    [next_job] = submit(db, config={"steps": 2})
    wait_until(lambda: get(db, next_job).status.finished, timeout_s=60)
    assert get(db, next_job).status is JobStatus.succeeded
