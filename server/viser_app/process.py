"""The viser app as a process: `vmc viser` runs it; `vmc serve` starts it as a child and restarts it if it dies.

A child process, not a thread of the API: a crash in rendering or physics must not take the API down, and the
real-time loop should not share the API's interpreter lock. A crash mid-recording leaves a `.partial` episode;
the restarted app recovers it at start (server/startup.py), so the frames already recorded are kept.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from server.settings import Settings
from server.supervisor import redact_tokens_in_logs, settings_env

if TYPE_CHECKING:
    from collections.abc import Callable

log = logging.getLogger("vmc.viser")

PARENT_ENV = "VMC_VISER_PARENT_PID"
RESTART_DELAY_S = 2.0
MAX_RESTART_DELAY_S = 60.0
MAX_START_FAILURES = 5  # exits in a row, each before the child stayed up MAX_RESTART_DELAY_S: given up
STDERR_LINES_KEPT = 40
MAX_ERROR_CHARS = 1000
DEFAULT_TASK = "reach_tr"
# What the app's teleop logs when the real robot faults and when it is re-armed; `vmc serve` follows them for /health.
ROBOT_FAULT = "robot fault: "
ROBOT_REARMED = "robot re-armed"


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
    env["VMC_ALLOWED_HOSTS"] = ",".join(settings.allowed_hosts)
    env["VMC_TRUST_PROXY"] = str(settings.trust_proxy).lower()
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
    settings.check_bind()
    redact_tokens_in_logs()
    port = settings.viser_port
    check_port_free(settings.host, port)  # before the imports of Drake and viser: a taken port fails in a moment

    from server.db.engine import Database
    from server.robot_station import robot_factory
    from server.services.sessions import session_valid
    from server.startup import prepare
    from server.viser_app.app import ViserApp
    from server.viser_app.inspection import inspection_tools
    from server.viser_app.recording import TeleopRecorder, load_tasks
    from server.viser_app.teleop import TeleopSession
    from server.viser_app.teleop_tool import TeleopTool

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
            make_robot=robot_factory(settings),
        )
    )
    token = settings.api_token
    sessions = None if token is None else (lambda cookie: session_valid(db, cookie, token))
    app = ViserApp(settings, [tool, *inspection_tools(settings, db)], port=port, session_valid=sessions)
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


@dataclass(frozen=True)
class ViserState:
    """How the supervised viser child is doing: `running`, `restarting` (down, back-off) or `failed` (gave up)."""

    status: Literal["running", "restarting", "failed"]
    error: str | None = None  # why it last exited, from its exit code and the end of its stderr
    restarts: int = 0
    robot_fault: str | None = None  # the real robot's fault, as the app's teleop last logged it


_supervised: ViserProcess | None = None  # the one viser child this process supervises (`vmc serve`), if any


def supervised_viser() -> ViserState | None:
    """The state of the viser child this process supervises, or None when it supervises none."""
    return _supervised.state if _supervised is not None else None


class ViserProcess:
    """The viser app as a child of `vmc serve`, started again (with growing delays) whenever it exits.

    A child that keeps exiting soon after its start (a broken task config, a port taken by someone else) is given
    up after `max_start_failures` tries in a row: retrying will not fix it, and /health says why it is down.
    """

    def __init__(
        self,
        settings: Settings,
        restart_delay_s: float = RESTART_DELAY_S,
        max_start_failures: int = MAX_START_FAILURES,
    ) -> None:
        self.settings = settings
        self.restart_delay_s = restart_delay_s
        self.max_start_failures = max_start_failures
        self.proc: subprocess.Popen[bytes] | None = None
        self.state = ViserState("running")
        self._stderr_tail: deque[str] = deque(maxlen=STDERR_LINES_KEPT)
        self._reader: threading.Thread | None = None
        self._stopping = threading.Event()
        self._monitor: threading.Thread | None = None

    def _spawn(self) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "viser"], env=viser_env(self.settings), stderr=subprocess.PIPE
        )
        self._stderr_tail = deque(maxlen=STDERR_LINES_KEPT)
        self._reader = threading.Thread(
            target=_forward_stderr, args=(proc, self._stderr_tail, self._on_line), name="viser-stderr", daemon=True
        )
        self._reader.start()
        return proc

    def _on_line(self, line: str) -> None:
        """Follow the robot's fault in the app's log (`robot fault: ...`, `robot re-armed`)."""
        if ROBOT_FAULT in line:
            fault = line.split(ROBOT_FAULT, 1)[1].strip()
            self.state = dataclasses.replace(self.state, robot_fault=fault)
        elif ROBOT_REARMED in line:
            self.state = dataclasses.replace(self.state, robot_fault=None)

    def start(self) -> None:
        global _supervised
        self.proc = self._spawn()
        _supervised = self
        log.info("started the viser app (pid %d) on port %d", self.proc.pid, self.settings.viser_port)
        self._monitor = threading.Thread(target=self._watch, name="viser-supervisor", daemon=True)
        self._monitor.start()

    def _exit_reason(self, proc: subprocess.Popen[bytes]) -> str:
        if self._reader is not None:
            self._reader.join(timeout=5)  # the last lines of a child that just exited may still be in the pipe
        reason = f"the viser app exited with code {proc.returncode}: {summarize_stderr(list(self._stderr_tail))}"
        token = self.settings.api_token
        return reason.replace(token, "<redacted>") if token else reason  # /health shows it to anyone

    def _watch(self) -> None:
        delay = self.restart_delay_s
        failures = 0
        started = time.monotonic()
        while not self._stopping.wait(0.5):
            assert self.proc is not None
            if self.proc.poll() is None:
                if time.monotonic() - started > MAX_RESTART_DELAY_S:
                    delay, failures = self.restart_delay_s, 0  # it stayed up: a later crash restarts quickly again
                continue
            error = self._exit_reason(self.proc)
            failures += 1
            if failures >= self.max_start_failures:
                self.state = ViserState("failed", f"{error} (gave up after {failures} tries)", self.state.restarts)
                log.error("%s; gave up after %d tries: fix it and restart vmc serve", error, failures)
                return
            self.state = ViserState("restarting", error, self.state.restarts)
            log.warning("%s; starting it again in %.0f s", error, delay)
            if self._stopping.wait(delay):
                return
            self.proc = self._spawn()
            self.state = ViserState("running", error, self.state.restarts + 1)
            started = time.monotonic()
            delay = min(2 * delay, MAX_RESTART_DELAY_S)

    def stop(self) -> None:
        """SIGTERM the app, kill it if it hangs (an unsaved recording is recovered at the next start)."""
        global _supervised
        self._stopping.set()
        if _supervised is self:
            _supervised = None
        if self._monitor is not None:
            self._monitor.join()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _forward_stderr(proc: subprocess.Popen[bytes], tail: deque[str], on_line: Callable[[str], None]) -> None:
    """Copy the child's stderr to ours line by line (its logs stay visible), keep the last lines, and hand each to
    `on_line`."""
    assert proc.stderr is not None
    for raw in iter(proc.stderr.readline, b""):
        line = raw.decode(errors="replace")
        sys.stderr.write(line)
        sys.stderr.flush()
        if line.strip():
            tail.append(line.rstrip())
            on_line(line)
    proc.stderr.close()


def summarize_stderr(lines: list[str]) -> str:
    """Why a child exited, from the end of its stderr: the `vmc: error:` message, or the traceback's last line."""
    for i in range(len(lines) - 1, -1, -1):
        if lines[i].startswith("vmc: error:"):
            message = " ".join(line.strip() for line in lines[i:] if "errors.pydantic.dev" not in line)
            return message[:MAX_ERROR_CHARS]
    return lines[-1][:MAX_ERROR_CHARS] if lines else "no output"
