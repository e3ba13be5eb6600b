"""Real worker processes: exactly-once under contention, SIGKILL recovery with resume, SIGTERM release, and a
worker whose `vmc serve` is gone giving its job back."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections import Counter
from collections.abc import Callable, Iterator
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Job, JobStatus
from server.jobs.catalogue import BUILTIN
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.settings import Settings
from tests.conftest import worker_env
from tests.waiting import wait_for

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
        return [jobs.submit(s, JobCreate(kind="count", **body), BUILTIN).id for _ in range(count)]


def get(db: Database, job_id: int) -> Job:
    with db.read() as s:
        return jobs.get(s, job_id)


def metric_points(db: Database, job_id: int) -> list[tuple[int, float]]:
    """The (step, value) points of a `count` job's series, in step order."""
    with db.read() as s:
        rows, _ = jobs.metrics(s, job_id, "count", 0, 500)
        return [(m.step, m.value) for m in rows]


def test_four_workers_run_two_hundred_jobs_exactly_once(db: Database, settings: Settings, workers: Workers) -> None:
    ids = submit(db, 200, config={"steps": 1})
    for _ in range(4):
        workers.start()

    def all_done() -> bool:
        with db.read() as s:
            statuses = s.scalars(select(Job.status).where(Job.id.in_(ids))).all()
        return all(st.finished for st in statuses)

    wait_for(all_done, timeout_s=300)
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
    wait_for(lambda: get(db, job_id).progress >= 0.25)
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=10)
    assert get(db, job_id).status is JobStatus.running  # nobody knows yet: the lease has to expire
    workers.start()
    wait_for(lambda: get(db, job_id).status.finished)
    job = get(db, job_id)
    assert job.status is JobStatus.succeeded
    assert job.attempts == 2
    assert job.result is not None and job.result["resumed_from"] >= 10
    log = (settings.data_dir / "jobs" / str(job_id) / "log.txt").read_text()
    assert "resuming from checkpoint" in log


def test_a_job_resumed_after_sigkill_stores_each_steps_metric_once(
    db: Database, settings: Settings, workers: Workers
) -> None:
    # No checkpoint before step 30, well after the kill: the second attempt repeats every step the first stored.
    [job_id] = submit(db, config={"steps": 60, "step_seconds": 0.1, "checkpoint_every": 30}, max_attempts=3)
    victim = workers.start()
    wait_for(lambda: get(db, job_id).progress >= 0.2)
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=10)
    assert metric_points(db, job_id), "the first attempt stored no points before it was killed"
    workers.start()
    wait_for(lambda: get(db, job_id).status.finished)
    job = get(db, job_id)
    assert job.status is JobStatus.succeeded and job.attempts == 2
    assert metric_points(db, job_id) == [(step, float(step + 1)) for step in range(60)]


def test_sigterm_releases_the_job_and_another_worker_resumes_it(
    db: Database, settings: Settings, workers: Workers
) -> None:
    [job_id] = submit(db, config={"steps": 40, "step_seconds": 0.1, "checkpoint_every": 1000})
    first = workers.start()
    wait_for(lambda: get(db, job_id).progress >= 0.2)
    first.send_signal(signal.SIGTERM)
    assert first.wait(timeout=30) == 0
    job = get(db, job_id)
    assert job.status is JobStatus.queued and job.attempts == 0
    workers.start()
    wait_for(lambda: get(db, job_id).status.finished)
    job = get(db, job_id)
    assert job.status is JobStatus.succeeded and job.attempts == 1
    assert job.result is not None and job.result["resumed_from"] >= 8


def test_cancelling_a_running_job_in_a_worker_process(db: Database, workers: Workers) -> None:
    [long_job] = submit(db, config={"steps": 100000, "step_seconds": 0.01})
    workers.start()
    wait_for(lambda: get(db, long_job).status is JobStatus.running)
    with db.write() as s:
        jobs.cancel(s, long_job)
    wait_for(lambda: get(db, long_job).status.finished, timeout_s=60)
    assert get(db, long_job).status is JobStatus.cancelled
    [next_job] = submit(db, config={"steps": 2})
    wait_for(lambda: get(db, next_job).status.finished, timeout_s=60)
    assert get(db, next_job).status is JobStatus.succeeded


# What `vmc serve` does for its workers (server/supervisor.py), in a process the test can SIGKILL.
SUPERVISOR = """
import time
from server.settings import Settings
from server.supervisor import WorkerPool
pool = WorkerPool(Settings(), 1)
pool.start()
print(pool.procs[0].pid, flush=True)
time.sleep(600)
"""


def running(pid: int) -> bool:
    """Whether `pid` is a live process (an exited orphan nobody reaped yet counts as gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def orphan_the_worker_running(db: Database, settings: Settings, job_id: int, started: Callable[[Job], bool]) -> None:
    """Start a supervisor with one worker, SIGKILL the supervisor once `started(job)`, wait for the worker to exit."""
    with (settings.data_dir.parent / "supervisor.log").open("wb") as errors:
        parent = subprocess.Popen(
            [sys.executable, "-c", SUPERVISOR], env=worker_env(settings), stdout=subprocess.PIPE, stderr=errors
        )
    assert parent.stdout is not None
    worker_pid = int(parent.stdout.readline())
    try:
        wait_for(lambda: started(get(db, job_id)))
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        wait_for(lambda: not running(worker_pid), timeout_s=60)
    finally:
        if running(worker_pid):
            os.kill(worker_pid, signal.SIGKILL)
        parent.stdout.close()


def assert_released(job: Job) -> None:
    """Given back to the queue, not failed and not run to its end; no lease, no attempt spent."""
    assert job.status is JobStatus.queued, job.message
    assert job.worker_id is None and job.lease_expires_at is None and job.attempts == 0
    assert "is gone" in job.message


def test_a_worker_whose_vmc_serve_is_sigkilled_releases_its_job_and_exits(
    db: Database, settings: Settings, workers: Workers
) -> None:
    [job_id] = submit(db, config={"steps": 200, "step_seconds": 0.05, "checkpoint_every": 100000})
    orphan_the_worker_running(db, settings, job_id, lambda job: job.progress >= 0.05)
    assert_released(get(db, job_id))
    log = (settings.data_dir / "jobs" / str(job_id) / "log.txt").read_text()
    assert "released: vmc serve is gone" in log
    workers.start()  # another worker resumes it from the checkpoint saved on the way out
    wait_for(lambda: get(db, job_id).status.finished)
    job = get(db, job_id)
    assert job.status is JobStatus.succeeded and job.attempts == 1
    assert job.result is not None and job.result["resumed_from"] >= 10


def test_an_orphaned_worker_whose_handler_never_checks_releases_its_job_after_one_lease(
    db: Database, settings: Settings
) -> None:
    # A step sleeps a minute without a `ctx.check()`: the worker gives up waiting for the handler.
    [job_id] = submit(db, config={"steps": 2, "step_seconds": 60})

    def sleeping(job: Job) -> bool:  # two heartbeats in: the handler is long past its first check, in the sleep
        beats = settings.worker_heartbeat_seconds * 2
        if job.started_at is None or job.heartbeat_at is None:
            return False
        return job.heartbeat_at - job.started_at > timedelta(seconds=beats)

    orphan_the_worker_running(db, settings, job_id, sleeping)
    assert_released(get(db, job_id))
    log = (settings.data_dir / "jobs" / str(job_id) / "log.txt").read_text()
    assert "the handler did not stop" in log
