"""The context a handler receives: progress, metrics, logs, artifacts, checkpoints, and "should I stop?"."""

from __future__ import annotations

import os
import pickle
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import delete, update
from sqlalchemy.dialects import postgresql, sqlite

from server.db.base import utcnow
from server.db.engine import Database
from server.db.models import Artifact, Job, Metric
from server.queue import leases
from server.schemas.jobs import JobCreate
from server.services import artifacts
from server.services import jobs as job_service
from sim.atomic_io import atomic_open, fsync_dir

if TYPE_CHECKING:
    import torch

    from server.queue.kinds import JobCatalogue

CHECKPOINTS_KEPT = 2
FLUSH_MIN_SECONDS = 1.0


class StopReason(StrEnum):
    cancelled = "cancelled"
    shutdown = "shutdown"
    lease_lost = "lease_lost"
    parent_gone = "parent_gone"


# Reasons that give the job back to the queue (after a checkpoint) rather than end it.
RELEASING = (StopReason.shutdown, StopReason.parent_gone)


class JobStopped(Exception):
    """Raised by `JobContext.check()` when the job must stop now."""

    def __init__(self, reason: StopReason) -> None:
        super().__init__(f"job stopped: {reason.value}")
        self.reason = reason


class JobContext:
    """Handed to `run(config, ctx)`. Thread-safe; a background thread flushes and renews the lease."""

    def __init__(
        self,
        db: Database,
        data_dir: Path,
        job_id: int,
        worker_id: str,
        attempt: int,
        lease_seconds: float,
        heartbeat_seconds: float,
        on_progress: Callable[[float, str | None], None] | None = None,
        on_beat: Callable[[JobContext], None] | None = None,
        workers: int = 1,
        catalogue: JobCatalogue | None = None,
        device: str | None = None,
    ) -> None:
        """`workers`: how many local workers the server runs (`Settings.workers`), the default spread of a job
        that splits its work into child jobs; handlers read it here rather than building their own settings.
        `catalogue`: the kinds the jobs a handler queues (`queue_jobs`) may have. `device`: the worker's
        `Settings.device`, where a job whose config names none runs its networks (None: VMC_DEVICE, read when a
        handler asks)."""
        self.db = db
        self.workers = workers
        self.catalogue = catalogue
        self._device = device
        self._on_progress = on_progress
        self._on_beat = on_beat
        self.data_dir = data_dir.resolve()
        self.job_id = job_id
        self.worker_id = worker_id
        self.attempt = attempt
        self.checkpoint_dir = checkpoint_folder(self.data_dir, job_id)
        self.job_dir = self.checkpoint_dir.parent
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        self._lease_seconds = lease_seconds
        self._heartbeat_seconds = heartbeat_seconds
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._done = threading.Event()
        self._stop: StopReason | None = None
        self._progress: float | None = None
        self._message: str | None = None
        self._metrics: list[tuple[int, str, float]] = []
        self._last_flush = 0.0
        self._thread: threading.Thread | None = None

    # -- what handlers call --------------------------------------------------------------------------------
    def progress(self, fraction: float, message: str | None = None) -> None:
        """Report progress 0..1 (stored at most about once a second, and at every heartbeat)."""
        with self._lock:
            self._progress = fraction
            if message is not None:
                self._message = message
        if self._on_progress is not None:
            self._on_progress(fraction, message)
        if time.monotonic() - self._last_flush >= FLUSH_MIN_SECONDS:
            self._wake.set()

    def metric(self, step: int, name: str, value: float) -> None:
        """Record one point of a series (loss curves); buffered and written in batches.

        A point of a step already stored replaces it: a resumed job repeats the steps after its checkpoint.
        """
        with self._lock:
            self._metrics.append((int(step), name, float(value)))

    def log(self, line: str) -> None:
        """Append a timestamped line to the job's log file."""
        stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
        with open(self.job_dir / "log.txt", "a", encoding="utf-8") as f:
            f.write(f"{stamp} [{self.worker_id}] {line}\n")

    @property
    def device_setting(self) -> str:
        """The worker's device setting (auto, cpu, cuda, cuda:N): where jobs whose config names none run."""
        if self._device is None:
            from server.settings import Settings

            self._device = Settings().device
        return self._device

    def record_device(self, device: torch.device) -> None:
        """Store on the job's row where it runs its networks (`jobs.device`: cpu, cuda:0) and what that is
        (`jobs.device_name`: the GPU's or the processor's name); the job's page shows them."""
        from ml.device import device_name

        name = device_name(device)[:200]
        with self.db.write() as session:
            session.execute(update(Job).where(Job.id == self.job_id).values(device=str(device), device_name=name))
        self.log(f"networks on {device} ({name})")

    @property
    def stop_requested(self) -> StopReason | None:
        """Why the job should stop (cancelled, worker shutting down, lease lost), or None."""
        return self._stop

    def check(self, checkpoint: Callable[[], Any] | None = None) -> None:
        """Raise `JobStopped` if the job must stop; when it goes back to the queue first save `checkpoint()`."""
        reason = self._stop
        if reason is None:
            return
        if reason in RELEASING and checkpoint is not None:
            self.save_checkpoint(-1, checkpoint())
        raise JobStopped(reason)

    def save_checkpoint(self, step: int, state: Any) -> Path:
        """Atomically write `state` (picklable; tensors too) as the newest checkpoint; keep the last few.

        `step=-1` means "at the step recorded inside `state`" and is ordered after every numbered checkpoint of
        the same attempt.
        """
        path = self._next_checkpoint_path()
        with atomic_open(path, "wb") as f:
            pickle.dump({"step": step, "state": state}, f, protocol=pickle.HIGHEST_PROTOCOL)
        self._keep_checkpoint(step, path)
        return path

    def adopt_checkpoint(self, step: int, source: Path) -> Path:
        """Take a checkpoint file written in `save_checkpoint`'s format by another process (a pickle of
        {"step": step, "state": state}; rank 0 of a distributed training writes them in the job's folder) as the
        newest checkpoint: moved into the checkpoint folder (the same file system), registered, the oldest pruned."""
        path = self._next_checkpoint_path()
        os.replace(source, path)
        fsync_dir(self.checkpoint_dir)
        self._keep_checkpoint(step, path)
        return path

    def _next_checkpoint_path(self) -> Path:
        return self.checkpoint_dir / f"ckpt_{time.time_ns():020d}.pkl"

    def _keep_checkpoint(self, step: int, path: Path) -> None:
        """Register the newest checkpoint `path`, dropping (files and rows) all but the last few."""
        old = sorted(self.checkpoint_dir.glob("ckpt_*.pkl"))[:-CHECKPOINTS_KEPT]
        for stale in old:
            stale.unlink(missing_ok=True)
        with self.db.write() as session:
            rels = [str(p.relative_to(self.data_dir)) for p in old]
            if rels:
                session.execute(delete(Artifact).where(Artifact.job_id == self.job_id, Artifact.path.in_(rels)))
            meta = {"step": step, "attempt": self.attempt}
            artifacts.register(session, self.data_dir, path, "checkpoint", job_id=self.job_id, meta=meta)

    def load_checkpoint(self) -> Any | None:
        """The state of the newest readable checkpoint, or None when the job starts fresh."""
        newest = self.newest_checkpoint()
        return newest[1] if newest is not None else None

    def newest_checkpoint(self) -> tuple[Path, Any] | None:
        """(file, state) of the newest readable checkpoint, or None when the job starts fresh."""
        return newest_checkpoint(self.checkpoint_dir, self.log)

    def add_artifact(self, kind: str, path: Path, metadata: dict[str, Any] | None = None) -> int:
        """Register a file under the data folder as an artifact of this job; returns its id.

        Registering the same file again (a resumed job repeating its last steps) updates that artifact's row.
        """
        with self.db.write() as session:
            return artifacts.register(session, self.data_dir, path, kind, job_id=self.job_id, meta=metadata).id

    @contextmanager
    def queue_jobs(self) -> Iterator[Callable[[str, dict[str, Any], list[int]], int]]:
        """Queue further jobs, all in one transaction (all of them or none): yields `submit(kind, config,
        depends_on) -> job id`, checked like any submission against the worker's catalogue. They take this job's
        priority (an evaluation queued first runs its shards first)."""
        if self.catalogue is None:
            raise RuntimeError("this job context has no catalogue to queue jobs from")
        catalogue = self.catalogue
        with self.db.write() as session:
            parent = session.get(Job, self.job_id)
            priority = parent.priority if parent is not None else 0

            def submit(kind: str, config: dict[str, Any], depends_on: list[int]) -> int:
                body = JobCreate(kind=kind, config=config, depends_on=depends_on, priority=priority)
                return job_service.submit(session, body, catalogue).id

            yield submit

    # -- what the worker calls -----------------------------------------------------------------------------
    def request_stop(self, reason: StopReason) -> None:
        """Ask the handler to stop at its next `check()`; the first reason wins."""
        if self._stop is None:
            self._stop = reason

    def start_heartbeats(self) -> None:
        """Start the thread that renews the lease and flushes progress and metrics."""
        self._thread = threading.Thread(target=self._beat_loop, name=f"heartbeat-{self.job_id}", daemon=True)
        self._thread.start()

    def stop_heartbeats(self) -> None:
        """Stop the heartbeat thread and write whatever is still buffered."""
        self._done.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join()
        self.flush()

    def flush(self) -> None:
        """Write buffered metrics and progress, renew the lease, and learn about cancellation."""
        with self._lock:
            metrics, self._metrics = self._metrics, []
            progress, message = self._progress, self._message
        self._last_flush = time.monotonic()
        if metrics:
            write_metrics(self.db, self.job_id, metrics)
        beat = leases.heartbeat(self.db, self.job_id, self.worker_id, self._lease_seconds, progress, message)
        if not beat.lease_held:
            self.request_stop(StopReason.lease_lost)
        elif beat.cancel_requested:
            self.request_stop(StopReason.cancelled)

    def _beat_loop(self) -> None:
        while not self._done.is_set():
            self._wake.wait(self._heartbeat_seconds)
            self._wake.clear()
            if self._done.is_set():
                return
            try:
                if self._on_beat is not None:
                    self._on_beat(self)
                self.flush()
            except Exception as exc:  # a database hiccup must not kill the job; the lease decides
                self.log(f"heartbeat failed: {exc!r}")


def checkpoint_folder(data_dir: Path, job_id: int) -> Path:
    """Where a job's checkpoints are (`JobContext.checkpoint_dir`)."""
    return data_dir / "jobs" / str(job_id) / "checkpoints"


def newest_checkpoint(folder: Path, log: Callable[[str], None]) -> tuple[Path, Any] | None:
    """(file, state) of the newest readable checkpoint in a job's checkpoint folder; unreadable ones are logged."""
    for path in sorted(folder.glob("ckpt_*.pkl"), reverse=True):
        try:
            with open(path, "rb") as f:
                return path, pickle.load(f)["state"]
        except (OSError, EOFError, pickle.UnpicklingError, KeyError) as exc:
            log(f"skipping unreadable checkpoint {path}: {exc}")
    return None


def write_metrics(db: Database, job_id: int, points: list[tuple[int, str, float]]) -> None:
    """Store (step, name, value) points of a job, one row per (name, step): a later point replaces an earlier one."""
    latest = {(step, name): value for step, name, value in points}  # one statement may not touch a row twice
    now = utcnow()
    rows = [
        {"job_id": job_id, "step": step, "name": name, "value": value, "created_at": now}
        for (step, name), value in latest.items()
    ]
    insert = sqlite.insert if db.is_sqlite else postgresql.insert
    stmt = insert(Metric)
    upsert = stmt.on_conflict_do_update(
        index_elements=[Metric.job_id, Metric.name, Metric.step],
        set_={"value": stmt.excluded.value, "created_at": stmt.excluded.created_at},
    )
    with db.write() as session:
        session.execute(upsert, rows)
