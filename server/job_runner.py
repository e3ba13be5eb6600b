"""Run a job and everything that depends on it from the command line, with helper worker processes.

The jobs go through the queue like any other (they show in the dashboard); this process works on them itself
and `helpers` extra `vmc worker` processes take the ones it is not running, so an evaluation's shards roll out
side by side. The helpers are stopped (releasing whatever they hold) when the tree is done.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Job, JobDependency, JobStatus
from server.settings import Settings

FINISHED = (JobStatus.succeeded, JobStatus.failed, JobStatus.cancelled)
POLL_S = 1.0
STOPPED = "stopped by a signal: the job that was running was given back to the queue; the same command resumes"


def descendants(db: Database, roots: list[int]) -> list[int]:
    """Every job that depends, directly or not, on one of `roots` (roots included), in id order."""
    seen = set(roots)
    frontier = list(roots)
    with db.read() as s:
        while frontier:
            children = s.scalars(select(JobDependency.job_id).where(JobDependency.parent_id.in_(frontier))).all()
            frontier = [c for c in children if c not in seen]
            seen.update(frontier)
    return sorted(seen)


def share_cores(processes: int) -> int:
    """Give each of `processes` working processes an equal share of the cores for torch's intra-op threads.

    Without this every process starts as many threads as there are cores and they slow each other down. Sets the
    share for this process and, through OMP_NUM_THREADS, for the helper workers it starts next. An
    OMP_NUM_THREADS the user set is kept.
    """
    import torch

    threads = int(os.environ.get("OMP_NUM_THREADS") or max(1, (os.cpu_count() or 1) // processes))
    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)
    return threads


def run_tree(
    settings: Settings,
    db: Database,
    roots: list[int],
    helpers: int = 0,
    on_progress: Callable[[int, str, float, str | None], None] | None = None,
    children_of: list[int] | None = None,
) -> dict[int, Job]:
    """Run `roots` and their descendants to the end; returns every job of the tree by id (detached rows). With
    `children_of` the tree is `roots` and the descendants of `children_of` only (the jobs those queue as they run,
    an evaluation's shards), so that a job someone else made depend on a root is not run here. SIGTERM or SIGINT
    stop it: the running job checkpoints and is released, nothing more is claimed, and it exits with `STOPPED`
    (SystemExit)."""
    from server.jobs.catalogue import BUILTIN
    from server.queue import leases
    from server.queue.worker import Worker
    from server.supervisor import WorkerPool

    if helpers > 0:
        share_cores(helpers + 1)
    pool = WorkerPool(settings, helpers) if helpers > 0 else None
    current: dict[str, object] = {"id": 0, "kind": ""}

    def show(fraction: float, message: str | None) -> None:
        if on_progress is not None:
            on_progress(int(current["id"]), str(current["kind"]), fraction, message)  # type: ignore[call-overload]

    # This process runs the tree's jobs whatever they need (it was asked to run them here); helpers claim by offers.
    worker = Worker(settings, db, BUILTIN, on_progress=show, claim_any=True)
    worker.install_signal_handlers()
    if pool is not None:
        pool.start()
    try:
        while True:
            if worker.stopping:
                raise SystemExit(STOPPED)
            tree = descendants(db, roots) if children_of is None else sorted({*roots, *descendants(db, children_of)})
            with db.read() as s:
                jobs = {j.id: j for j in s.scalars(select(Job).where(Job.id.in_(tree)))}
                s.expunge_all()
            waiting = [j for j in jobs.values() if j.status not in FINISHED]
            if not waiting:
                return jobs
            ran = False
            for job in sorted(waiting, key=lambda j: j.id):
                if job.status is JobStatus.queued:
                    current.update(id=job.id, kind=job.kind)
                    if worker.run_one(job.id):
                        ran = True
                        break
            if not ran and not set(leases.reclaim_expired(db)) & set(jobs):  # a worker holding one died: here next
                time.sleep(POLL_S)  # the rest is running in a helper, or waits for a parent there
    finally:
        worker.close()
        if pool is not None:
            pool.stop()
