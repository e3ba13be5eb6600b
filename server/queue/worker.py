"""A worker process: claim a job, run its handler under a heartbeat lease, record the outcome, repeat.

SIGTERM/SIGINT: the running handler is asked to checkpoint and stop at its next `ctx.check()`, the job goes back
to the queue for another worker, and the process exits.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import traceback
import uuid
from collections.abc import Callable
from types import FrameType

from server.db.engine import Database
from server.db.models import JobStatus
from server.queue import leases
from server.queue.context import JobContext, JobStopped, StopReason
from server.queue.registry import get_kind
from server.settings import Settings

log = logging.getLogger("vmc.worker")


def new_worker_id() -> str:
    """A worker id that names the machine and process."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


class Worker:
    """Runs jobs from the queue in this process."""

    def __init__(
        self,
        settings: Settings,
        db: Database,
        kinds: list[str] | None = None,
        on_progress: Callable[[float, str | None], None] | None = None,
    ) -> None:
        self.settings = settings
        self.db = db
        self.kinds = kinds
        self.on_progress = on_progress
        self.worker_id = new_worker_id()
        self._stopping = threading.Event()
        self._current: JobContext | None = None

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

    def run_forever(self) -> None:
        """Run jobs until stopped (or until the `vmc serve` that started this worker is gone)."""
        parent = os.environ.get("VMC_WORKER_PARENT_PID")
        while not self._stopping.is_set():
            if parent is not None and os.getppid() != int(parent):
                log.warning("worker %s: parent process %s is gone; exiting", self.worker_id, parent)
                return
            if not self.run_one():
                self._stopping.wait(self.settings.worker_poll_seconds)

    def run_one(self, job_id: int | None = None) -> bool:
        """Claim and run one job (or only `job_id`); False when there was nothing runnable."""
        claimed = leases.claim_next(self.db, self.worker_id, self.settings.worker_lease_seconds, self.kinds, job_id)
        if claimed is None:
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
        return True

    def _execute(self, claimed: leases.ClaimedJob, ctx: JobContext) -> None:
        status, result, error, message = JobStatus.failed, None, None, ""
        try:
            kind = get_kind(claimed.kind)
            config = kind.validate_config(claimed.config)
            result = kind.handler(config, ctx) or {}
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

    def _stopped(self, claimed: leases.ClaimedJob, ctx: JobContext, reason: StopReason) -> None:
        if reason is StopReason.cancelled:
            leases.finish(self.db, claimed.id, self.worker_id, JobStatus.cancelled, message="cancelled by request")
            ctx.log("cancelled by request")
        elif reason is StopReason.shutdown:
            leases.release(self.db, claimed.id, self.worker_id, f"released by {self.worker_id} (shutting down)")
            ctx.log("released: worker shutting down")
        else:
            ctx.log("lease lost; another worker owns the job now")
