"""`vmc serve`: the HTTP server in this process and N worker subprocesses beside it, restarted if they die."""

from __future__ import annotations

import copy
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
from typing import Any
from urllib.parse import unquote_plus

from server.settings import Settings

log = logging.getLogger("vmc.serve")

RESTART_DELAY_S = 2.0
# A value runs to the next `&` or blank, as the app's query parser reads it (`;` and `#` do not end it there).
_QUERY_PARAM = re.compile(r"([?&;])([^=&;#\s\"]*)=([^&\s]*)")


def redact_tokens(text: str) -> str:
    """`text` with the value of every `token` query parameter (however its name is encoded) replaced."""

    def redact(match: re.Match[str]) -> str:
        if unquote_plus(match.group(2)).strip().lower() != "token":
            return match.group(0)
        return f"{match.group(1)}{match.group(2)}=<redacted>"

    return _QUERY_PARAM.sub(redact, text)


class RedactTokens(logging.Filter):
    """A log filter that keeps tokens out of log lines: uvicorn's access log prints `GET /?token=...`."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact_tokens(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact_tokens(a) if isinstance(a, str) else a for a in record.args)
        return True


def redact_tokens_in_logs() -> None:
    """Put `RedactTokens` on the handlers of the root logger (what this process's own log lines go through)."""
    for handler in logging.getLogger().handlers:
        if not any(isinstance(f, RedactTokens) for f in handler.filters):
            handler.addFilter(RedactTokens())


def uvicorn_log_config() -> dict[str, Any]:
    """uvicorn's logging config with `RedactTokens` on each of its handlers (access and error logs)."""
    from uvicorn.config import LOGGING_CONFIG

    config = copy.deepcopy(LOGGING_CONFIG)
    config["filters"] = {"redact_tokens": {"()": RedactTokens}}
    for handler in config["handlers"].values():
        handler["filters"] = ["redact_tokens"]
    return config


def settings_env(settings: Settings) -> dict[str, str]:
    """Environment that gives a child process the same settings as this one."""
    env = dict(os.environ)
    env["VMC_DATA_DIR"] = str(settings.data_dir.resolve())
    env["VMC_DATABASE_URL"] = settings.resolved_database_url
    env["VMC_WORKER_LEASE_SECONDS"] = str(settings.worker_lease_seconds)
    env["VMC_WORKER_HEARTBEAT_SECONDS"] = str(settings.worker_heartbeat_seconds)
    env["VMC_WORKER_POLL_SECONDS"] = str(settings.worker_poll_seconds)
    env["VMC_DEVICE"] = settings.device
    env["VMC_ROBOT"] = settings.robot
    env["VMC_LCM_URL"] = settings.lcm_url
    env["VMC_LCM_CHANNEL_SUFFIX"] = settings.lcm_channel_suffix
    env["VMC_IIWA_SPEED_FRACTION"] = str(settings.iiwa_speed_fraction)
    env["VMC_CAMERAS"] = settings.resolved_cameras
    env["VMC_CALIBRATION_FILE"] = str(settings.resolved_calibration_file.resolve())
    if settings.worker_offers is not None:
        env["VMC_WORKER_OFFERS"] = ",".join(settings.worker_offers)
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
    redact_tokens_in_logs()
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
        # proxy_headers off: uvicorn would otherwise believe X-Forwarded-* from any local peer; the app reads them
        # itself, and only with VMC_TRUST_PROXY (server/api/auth.py).
        uvicorn.run(
            app,
            host=settings.host,
            port=settings.port,
            log_level="info",
            log_config=uvicorn_log_config(),
            proxy_headers=False,
        )
    finally:
        pool.stop()
