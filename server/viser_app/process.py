"""The viser app as a process: `vmc viser` runs it; `vmc serve` starts it as a child and restarts it if it dies.

A child process, not a thread of the API: a crash in rendering or physics must not take the API down, and the
real-time loop should not share the API's interpreter lock. A crash mid-recording leaves a `.partial` episode;
the restarted app recovers it at start (server/startup.py), so the frames already recorded are kept.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time

from server.settings import Settings
from server.supervisor import settings_env

log = logging.getLogger("vmc.viser")

PARENT_ENV = "VMC_VISER_PARENT_PID"
RESTART_DELAY_S = 2.0
MAX_RESTART_DELAY_S = 60.0
DEFAULT_TASK = "reach_tr"


class ViserPortBusyError(RuntimeError):
    """The configured port is taken (viser would silently move to another one)."""


def viser_env(settings: Settings) -> dict[str, str]:
    """Environment that gives the viser child the settings of `vmc serve`."""
    env = settings_env(settings)
    env["VMC_HOST"] = settings.host
    env["VMC_PORT"] = str(settings.port)
    env["VMC_VISER_PORT"] = str(settings.viser_port)
    env["VMC_TELEOP_HOLD_AFTER_S"] = str(settings.teleop_hold_after_s)
    env["VMC_TELEOP_RESOLUTION"] = json.dumps(list(settings.teleop_resolution))
    if settings.api_token is not None:
        env["VMC_API_TOKEN"] = settings.api_token
    else:
        env.pop("VMC_API_TOKEN", None)
    env[PARENT_ENV] = str(os.getpid())
    return env


def check_port_free(host: str, port: int) -> None:
    """Raise ViserPortBusyError if `port` cannot be bound on `host`."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host.strip("[]"), port))
        except OSError as exc:
            raise ViserPortBusyError(
                f"viser port {port} on {host} is taken ({exc.strerror}); set VMC_VISER_PORT"
            ) from exc


def run_viser_app(settings: Settings) -> int:
    """Serve the viser app until SIGTERM/SIGINT, the parent `vmc serve` exits, or the teleop loop fails."""
    from server.db.engine import Database
    from server.startup import prepare
    from server.viser_app.app import ViserApp
    from server.viser_app.inspection import inspection_tools
    from server.viser_app.recording import TeleopRecorder, load_tasks
    from server.viser_app.teleop import TeleopSession
    from server.viser_app.teleop_tool import TeleopTool

    settings.check_bind()
    port = settings.viser_port
    check_port_free(settings.host, port)
    db = Database.from_url(settings.resolved_database_url)
    prepare(settings, db)  # a no-op after `vmc serve`'s, except that it recovers what a crashed app left
    tasks = load_tasks(db)
    if not tasks:
        raise RuntimeError("no tasks in the database")
    tool = TeleopTool(
        lambda: TeleopSession(
            tasks,
            DEFAULT_TASK if DEFAULT_TASK in tasks else next(iter(tasks)),
            recorder=TeleopRecorder(db, settings.data_dir),
            hold_after_s=settings.teleop_hold_after_s,
            resolution=settings.teleop_resolution,
        )
    )
    app = ViserApp(settings, [tool, *inspection_tools(settings, db)], port=port)
    if app.port != port:
        app.close()
        raise ViserPortBusyError(f"viser bound port {app.port} instead of {port}")
    gate = "token required" if settings.api_token else "no token"
    print(f"viser app (teleop, correspondence, replay) on http://{settings.host}:{app.port}/ ({gate})", flush=True)

    stop = threading.Event()
    parent = int(os.environ.get(PARENT_ENV, "0"))
    signal.signal(signal.SIGTERM, lambda _signum, _frame: stop.set())
    # Under `vmc serve`, Ctrl-C reaches the whole process group; the parent stops this child itself (SIGTERM).
    signal.signal(signal.SIGINT, signal.SIG_IGN if parent else lambda _signum, _frame: stop.set())
    code = 0
    try:
        while not stop.wait(0.5):
            if parent and os.getppid() != parent:
                log.warning("vmc serve is gone; the viser app stops")
                break
            if tool.loop.error is not None:
                code = 1
                break
    finally:
        app.close()
    return code


class ViserProcess:
    """The viser app as a child of `vmc serve`, started again (with growing delays) whenever it exits."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.proc: subprocess.Popen[bytes] | None = None
        self._stopping = threading.Event()
        self._monitor: threading.Thread | None = None

    def _spawn(self) -> subprocess.Popen[bytes]:
        return subprocess.Popen([sys.executable, "-m", "server.cli", "viser"], env=viser_env(self.settings))

    def start(self) -> None:
        self.proc = self._spawn()
        log.info("started the viser app (pid %d) on port %d", self.proc.pid, self.settings.viser_port)
        self._monitor = threading.Thread(target=self._watch, name="viser-supervisor", daemon=True)
        self._monitor.start()

    def _watch(self) -> None:
        delay = RESTART_DELAY_S
        started = time.monotonic()
        while not self._stopping.wait(0.5):
            assert self.proc is not None
            if self.proc.poll() is None:
                if time.monotonic() - started > MAX_RESTART_DELAY_S:
                    delay = RESTART_DELAY_S  # it stayed up: a later crash restarts quickly again
                continue
            log.warning("the viser app exited with %s; starting it again in %.0f s", self.proc.returncode, delay)
            if self._stopping.wait(delay):
                return
            self.proc = self._spawn()
            started = time.monotonic()
            delay = min(2 * delay, MAX_RESTART_DELAY_S)

    def stop(self) -> None:
        """SIGTERM the app, kill it if it hangs (an unsaved recording is recovered at the next start)."""
        self._stopping.set()
        if self._monitor is not None:
            self._monitor.join()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
