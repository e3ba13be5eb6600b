"""A worker process: claim a job, run its handler under a heartbeat lease, record the outcome, repeat.

It claims only jobs that need no more than it offers (`server.queue.offers`: gpu, render) and keeps its row in the
`workers` table (`server.services.workers`) up to date: written at start, renewed while idle and at every heartbeat
of a running job, marked stopped when it exits.

SIGTERM/SIGINT: the running handler is asked to checkpoint and stop at its next `ctx.check()`, the job goes back
to the queue for another worker, and the process exits. A worker started by `vmc serve` does the same when that
parent is gone (SIGKILLed, crashed): the heartbeat thread notices it, so a long job does not run on unsupervised.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from types import FrameType

from server.db.engine import Database
from server.db.models import JobStatus
from server.queue import leases, offers
from server.queue.context import RELEASING, JobContext, JobStopped, StopReason
from server.queue.kinds import JobCatalogue
from server.queue.memory import release_claim, release_freed_memory
from server.services import workers
from server.settings import Settings

log = logging.getLogger("vmc.worker")

PARENT_ENV = "VMC_WORKER_PARENT_PID"
EXIT_ABANDONED = 3  # the handler ignored the stop request of an orphaned worker; its job was released anyway


def new_worker_id() -> str:
    """A worker id that names the machine and process."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


class Worker:
    """Runs jobs from the queue in this process."""

    def __init__(
        self,
        settings: Settings,
        db: Database,
        catalogue: JobCatalogue,
        kinds: list[str] | None = None,
        on_progress: Callable[[float, str | None], None] | None = None,
        *,
        claim_any: bool = False,
    ) -> None:
        """`catalogue`: the kinds this worker can run (the project's: `server.jobs.catalogue.BUILTIN`); `kinds`:
        claim only jobs of these. It claims only jobs that need no more than it offers (`settings.worker_offers`,
        else what the machine has); with `claim_any`, any job it is handed (`vmc train ...` runs its own here)."""
        self.catalogue = catalogue
        self.settings = settings
        self.db = db
        self.kinds = kinds
        self.on_progress = on_progress
        self.worker_id = new_worker_id()
        self.offers = offers.parse(settings.worker_offers) if settings.worker_offers is not None else offers.detect()
        self.claim_any = claim_any
        self._registered = False
        self._last_beat = 0.0
        self._stopping = threading.Event()
        self._current: JobContext | None = None
        parent = os.environ.get(PARENT_ENV)
        self.parent_pid = int(parent) if parent else None
        self._orphaned_at: float | None = None

    def install_signal_handlers(self) -> None:
        """SIGTERM and SIGINT ask the worker to release its job and exit."""
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        log.info("worker %s got signal %d: stopping", self.worker_id, signum)
        self.stop()

    def stop(self) -> None:
        """Stop after the current job checkpoints (or at once when idle)."""
        self._stopping.set()
        if self._current is not None:
            self._current.request_stop(StopReason.shutdown)

    @property
    def stopping(self) -> bool:
        """Whether a signal or `stop` asked this worker to stop."""
        return self._stopping.is_set()

    def parent_gone(self) -> bool:
        """Whether the `vmc serve` that started this worker has exited (its orphans are adopted by another pid)."""
        return self.parent_pid is not None and os.getppid() != self.parent_pid

    def register(self) -> None:
        """Write this worker's row (offers, host, pid, device) for the dashboard; the first claim does it too."""
        device = offers.describe_device(self.offers, self.settings.device)
        with self.db.write() as session:
            workers.register(
                session, self.worker_id, socket.gethostname(), os.getpid(), list(self.offers), self.kinds, device
            )
        self._registered = True
        self._last_beat = time.monotonic()

    def close(self) -> None:
        """Mark this worker's row stopped (it exits)."""
        if self._registered:
            with self.db.write() as session:
                workers.mark_stopped(session, self.worker_id)
            self._registered = False

    def _beat(self) -> None:
        self._last_beat = time.monotonic()
        with self.db.write() as session:
            workers.beat(session, self.worker_id)

    def run_forever(self) -> None:
        """Run jobs until stopped (or until the `vmc serve` that started this worker is gone)."""
        try:
            while not self._stopping.is_set():
                if self.parent_gone():
                    log.warning("worker %s: parent process %s is gone; exiting", self.worker_id, self.parent_pid)
                    return
                if not self.run_one():
                    self._stopping.wait(self.settings.worker_poll_seconds)
        finally:
            self.close()

    def run_one(self, job_id: int | None = None) -> bool:
        """Claim and run one job (or only `job_id`); False when there was nothing runnable or the worker is
        stopping (it claims nothing more)."""
        if self._stopping.is_set():
            return False
        if not self._registered:
            self.register()
        claimed = leases.claim_next(
            self.db,
            self.worker_id,
            self.settings.worker_lease_seconds,
            self.kinds,
            job_id,
            offers=None if self.claim_any else self.offers,
        )
        if claimed is None:
            if time.monotonic() - self._last_beat >= self.settings.worker_heartbeat_seconds:
                self._beat()  # idle, and still here
            return False
        ctx = JobContext(
            self.db,
            self.settings.data_dir,
            claimed.id,
            self.worker_id,
            claimed.attempt,
            self.settings.worker_lease_seconds,
            self.settings.worker_heartbeat_seconds,
            on_progress=self.on_progress,
            on_beat=self._on_beat,
            workers=self.settings.workers,
            catalogue=self.catalogue,
            device=self.settings.device,
        )
        self._current = ctx
        if self._stopping.is_set():
            ctx.request_stop(StopReason.shutdown)
        ctx.log(f"started attempt {claimed.attempt} of {claimed.max_attempts} (kind {claimed.kind})")
        ctx.start_heartbeats()
        try:
            self._execute(claimed, ctx)
        finally:
            self._current = None
            release_claim()
            release_freed_memory()  # what the job freed goes back to the machine, for the other workers' jobs
        return True

    def _execute(self, claimed: leases.ClaimedJob, ctx: JobContext) -> None:
        status, result, error, message = JobStatus.failed, None, None, ""
        try:
            kind = self.catalogue.get(claimed.kind)
            result = kind.run(kind.validate_config(claimed.config), ctx)
            status, message = JobStatus.succeeded, "succeeded"
        except JobStopped as stopped:
            ctx.stop_heartbeats()
            self._stopped(claimed, ctx, stopped.reason)
            return
        except Exception as exc:
            error = traceback.format_exc()
            message = f"{type(exc).__name__}: {exc}"
        ctx.stop_heartbeats()
        if not leases.finish(self.db, claimed.id, self.worker_id, status, result=result, error=error, message=message):
            ctx.log("lease was lost before the job finished; its outcome is dropped")
            return
        ctx.log(status.value if message == status.value else f"{status.value}: {message}")

    def _on_beat(self, ctx: JobContext) -> None:
        """At each heartbeat of the running job: its parent is watched; this worker is alive."""
        if self.parent_pid is not None:
            self._watch_parent(ctx)
        self._beat()

    def _watch_parent(self, ctx: JobContext) -> None:
        """At each heartbeat: once the parent is gone, stop the job; past one lease, release it and exit anyway."""
        if not self.parent_gone():
            return
        self._stopping.set()
        ctx.request_stop(StopReason.parent_gone)
        now = time.monotonic()
        if self._orphaned_at is None:
            self._orphaned_at = now
            ctx.log(f"vmc serve (pid {self.parent_pid}) is gone: stopping the job to release it")
        elif now - self._orphaned_at > self.settings.worker_lease_seconds:
            # The handler has not reached a `ctx.check()` in a whole lease; give the job back from here so it
            # resumes elsewhere from its last checkpoint, and end the process with the handler still in it.
            leases.release(self.db, ctx.job_id, self.worker_id, self._released_message(StopReason.parent_gone))
            ctx.log("released: vmc serve is gone and the handler did not stop; the worker exits")
            os._exit(EXIT_ABANDONED)

    def _released_message(self, reason: StopReason) -> str:
        why = "shutting down" if reason is StopReason.shutdown else f"vmc serve, pid {self.parent_pid}, is gone"
        return f"released by {self.worker_id} ({why})"

    def _stopped(self, claimed: leases.ClaimedJob, ctx: JobContext, reason: StopReason) -> None:
        if reason is StopReason.cancelled:
            leases.finish(self.db, claimed.id, self.worker_id, JobStatus.cancelled, message="cancelled by request")
            ctx.log("cancelled by request")
        elif reason in RELEASING:
            leases.release(self.db, claimed.id, self.worker_id, self._released_message(reason))
            ctx.log(f"released: {'worker shutting down' if reason is StopReason.shutdown else 'vmc serve is gone'}")
        else:
            ctx.log("lease lost; another worker owns the job now")
