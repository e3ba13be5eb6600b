"""`vmc serve`: the HTTP server in this process and N worker subprocesses beside it, restarted if they die."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time

from server.settings import Settings

log = logging.getLogger("vmc.serve")

RESTART_DELAY_S = 2.0


def settings_env(settings: Settings) -> dict[str, str]:
    """Environment that gives a child process the same settings as this one."""
    env = dict(os.environ)
    env["VMC_DATA_DIR"] = str(settings.data_dir.resolve())
    env["VMC_DATABASE_URL"] = settings.resolved_database_url
    env["VMC_WORKER_LEASE_SECONDS"] = str(settings.worker_lease_seconds)
    env["VMC_WORKER_HEARTBEAT_SECONDS"] = str(settings.worker_heartbeat_seconds)
    env["VMC_WORKER_POLL_SECONDS"] = str(settings.worker_poll_seconds)
    return env


class WorkerPool:
    """Local worker processes; a worker that exits on its own is started again."""

    def __init__(self, settings: Settings, count: int) -> None:
        self.settings = settings
        self.count = count
        self.procs: list[subprocess.Popen[bytes]] = []
        self._stopping = threading.Event()
        self._monitor: threading.Thread | None = None

    def _spawn(self) -> subprocess.Popen[bytes]:
        env = settings_env(self.settings)
        env["VMC_WORKER_PARENT_PID"] = str(os.getpid())  # the worker exits if `vmc serve` dies without stopping it
        return subprocess.Popen([sys.executable, "-m", "server.cli", "worker"], env=env)

    def start(self) -> None:
        self.procs = [self._spawn() for _ in range(self.count)]
        log.info("started %d worker process(es): %s", self.count, [p.pid for p in self.procs])
        self._monitor = threading.Thread(target=self._watch, daemon=True)
        self._monitor.start()

    def _watch(self) -> None:
        while not self._stopping.wait(RESTART_DELAY_S):
            for i, proc in enumerate(self.procs):
                if proc.poll() is not None and not self._stopping.is_set():
                    log.warning("worker %d exited with %s; starting another", proc.pid, proc.returncode)
                    self.procs[i] = self._spawn()

    def stop(self) -> None:
        """SIGTERM every worker (they release their jobs), then wait; kill what outlives the lease."""
        self._stopping.set()
        if self._monitor is not None:
            self._monitor.join()  # no restart can race the shutdown
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.settings.worker_lease_seconds
        for proc in self.procs:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def serve(settings: Settings) -> None:
    """Prepare the database, start the workers, serve HTTP until interrupted."""
    import uvicorn

    from server.api.app import create_app
    from server.db.engine import Database
    from server.startup import prepare

    settings.check_bind()
    prepare(settings, Database.from_url(settings.resolved_database_url))
    pool = WorkerPool(settings, settings.workers)
    if settings.workers:
        pool.start()
    # uvicorn re-raises the signal that stopped it once it is done; catch that so the workers get stopped.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, _frame: log.info("signal %d: shutting down", signum))
    try:
        app = create_app(settings, prepare_on_start=False)
        print(
            f"Visuomotor Correspondence on http://{settings.host}:{settings.port}/ (API docs at /docs)",
            flush=True,
        )
        uvicorn.run(app, host=settings.host, port=settings.port, log_level="info")
    finally:
        pool.stop()
