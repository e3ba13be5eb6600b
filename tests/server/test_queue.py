"""The queue's rules, in one process: priority, lineage, leases, retries, failures, cancellation."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from server.db.engine import Database
from server.db.models import Job, JobStatus
from server.jobs.catalogue import BUILTIN
from server.queue import leases
from server.queue.worker import Worker
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.settings import Settings
from tests.waiting import wait_for


def submit(db: Database, **body: object) -> int:
    with db.write() as s:
        return jobs.submit(s, JobCreate(kind="count", **body), BUILTIN).id


def status_of(db: Database, job_id: int) -> Job:
    with db.read() as s:
        return jobs.get(s, job_id)


def test_higher_priority_first_then_oldest(db: Database) -> None:
    low = submit(db, priority=0)
    high = submit(db, priority=10)
    low_too = submit(db, priority=0)
    order = [leases.claim_next(db, "w", 30).id for _ in range(3)]  # type: ignore[union-attr]
    assert order == [high, low, low_too]
    assert leases.claim_next(db, "w", 30) is None


def test_children_wait_for_parents_and_fail_with_them(db: Database, settings: Settings) -> None:
    parent = submit(db)
    child = submit(db, depends_on=[parent])
    grandchild = submit(db, depends_on=[child])
    claimed = leases.claim_next(db, "w", 30)
    assert claimed is not None and claimed.id == parent
    assert leases.claim_next(db, "w", 30) is None  # the child waits while its parent runs
    assert leases.finish(db, parent, "w", JobStatus.succeeded, result={})
    assert leases.claim_next(db, "w", 30).id == child  # type: ignore[union-attr]
    assert leases.finish(db, child, "w", JobStatus.failed, error="boom")
    grand = status_of(db, grandchild)
    assert grand.status is JobStatus.failed and f"parent job {child}" in (grand.error or "")


def test_expired_lease_requeues_then_gives_up_after_max_attempts(db: Database) -> None:
    job_id = submit(db, max_attempts=2)
    first = leases.claim_next(db, "worker-a", lease_seconds=0.05)
    assert first is not None and first.attempt == 1
    time.sleep(0.1)
    second = leases.claim_next(db, "worker-b", lease_seconds=0.05)
    assert second is not None and second.id == job_id and second.attempt == 2
    assert not leases.heartbeat(db, job_id, "worker-a", 30).lease_held  # the old holder lost it
    assert not leases.finish(db, job_id, "worker-a", JobStatus.succeeded)
    time.sleep(0.1)
    assert leases.claim_next(db, "worker-c", 30) is None
    job = status_of(db, job_id)
    assert job.status is JobStatus.failed
    assert "lease expired" in (job.error or "") and "2 of 2 attempts" in (job.error or "")


def test_handler_error_fails_the_job_with_its_traceback(db: Database, settings: Settings) -> None:
    job_id = submit(db, config={"steps": 5, "fail_at_step": 2})
    assert Worker(settings, db, BUILTIN).run_one()
    job = status_of(db, job_id)
    assert job.status is JobStatus.failed
    assert "RuntimeError: asked to fail at step 2" in (job.error or "")
    assert "Traceback" in (job.error or "")


def test_running_job_sees_cancellation_at_next_heartbeat(db: Database, settings: Settings) -> None:
    job_id = submit(db, config={"steps": 100000, "step_seconds": 0.01})
    worker = Worker(settings, db, BUILTIN)
    thread = threading.Thread(target=worker.run_one)
    thread.start()
    wait_for(lambda: status_of(db, job_id).status is JobStatus.running)
    with db.write() as s:
        assert jobs.cancel(s, job_id).status is JobStatus.running  # asked, not yet seen
    thread.join(timeout=30)
    assert not thread.is_alive()
    job = status_of(db, job_id)
    assert job.status is JobStatus.cancelled and job.progress < 1.0


def test_stop_releases_the_job_with_a_checkpoint(db: Database, settings: Settings) -> None:
    job_id = submit(db, config={"steps": 100000, "step_seconds": 0.01, "checkpoint_every": 100000})
    worker = Worker(settings, db, BUILTIN)
    thread = threading.Thread(target=worker.run_one)
    thread.start()
    wait_for(lambda: status_of(db, job_id).progress > 0)
    worker.stop()
    thread.join(timeout=30)
    job = status_of(db, job_id)
    assert job.status is JobStatus.queued and job.attempts == 0 and job.worker_id is None
    resumed = Worker(settings, db, BUILTIN)
    thread = threading.Thread(target=resumed.run_one)
    thread.start()
    wait_for(lambda: status_of(db, job_id).status is JobStatus.running)
    resumed.stop()
    thread.join(timeout=30)
    log = (settings.data_dir / "jobs" / str(job_id) / "log.txt").read_text()
    assert "resuming from checkpoint at step" in log


def test_a_command_line_run_takes_over_a_job_of_its_tree_whose_worker_died(db: Database, settings: Settings) -> None:
    """`vmc train ...` runs a tree of jobs in its own process; one of them claimed by a worker that died (its lease
    runs out, nobody else is polling the queue) is queued again and run here instead of waited on forever."""
    from server.job_runner import run_tree

    job = submit(db, config={"steps": 2})
    assert leases.claim_next(db, "died", 0.2, job_id=job) is not None  # then the worker is gone

    def waited_forever(_signum: int, _frame: object) -> None:
        raise AssertionError("the run waited on the dead worker's job")

    previous = signal.signal(signal.SIGALRM, waited_forever)  # run_tree runs in the main thread (signal handlers)
    signal.alarm(30)
    try:
        done = run_tree(settings, db, [job])
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert done[job].status is JobStatus.succeeded and done[job].attempts == 2


def test_a_command_line_run_of_a_plan_leaves_jobs_others_made_depend_on_it_queued(
    db: Database, settings: Settings
) -> None:
    """`vmc experiment table1` runs its plan's jobs and what they queue; a job someone submitted by hand after
    the table's demonstrations is theirs to run, not the table's."""
    from server.job_runner import run_tree

    demos = submit(db, config={"steps": 1})
    with db.write() as s:
        planned = jobs.submit(s, JobCreate(kind="count", config={"steps": 1}, depends_on=[demos]), BUILTIN).id
        foreign = jobs.submit(s, JobCreate(kind="count", config={"steps": 2}, depends_on=[demos]), BUILTIN).id
    done = run_tree(settings, db, [demos, planned], children_of=[planned])
    assert sorted(done) == [demos, planned]
    assert {done[demos].status, done[planned].status} == {JobStatus.succeeded}
    assert status_of(db, foreign).status is JobStatus.queued


def test_a_command_line_run_stopped_by_sigterm_gives_its_job_back_and_claims_nothing_more(
    db: Database, settings: Settings
) -> None:
    """SIGTERM to `vmc experiment table1` (or any verb that runs jobs here): the running job is released, the
    jobs after it stay queued for the same command to resume, and the command exits instead of claiming on."""
    from server.job_runner import STOPPED, run_tree

    first = submit(db, config={"steps": 100000, "step_seconds": 0.01})
    with db.write() as s:
        second = jobs.submit(s, JobCreate(kind="count", config={"steps": 1}, depends_on=[first]), BUILTIN).id

    def terminate_once_running() -> None:
        wait_for(lambda: status_of(db, first).progress > 0)
        os.kill(os.getpid(), signal.SIGTERM)

    def went_on(_signum: int, _frame: object) -> None:
        raise AssertionError("the run went on claiming after SIGTERM")

    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGALRM)}
    signal.signal(signal.SIGALRM, went_on)
    signal.alarm(60)
    killer = threading.Thread(target=terminate_once_running)
    killer.start()
    try:
        with pytest.raises(SystemExit) as stopped:
            run_tree(settings, db, [first])
    finally:
        signal.alarm(0)
        killer.join(timeout=60)
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    assert str(stopped.value) == STOPPED
    job = status_of(db, first)
    assert job.status is JobStatus.queued and job.attempts == 0 and job.worker_id is None
    assert status_of(db, second).status is JobStatus.queued
