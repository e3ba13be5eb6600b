"""The teleop loop: `TeleopSession.tick` at the control rate in a thread of its own, each snapshot handed on."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from server.viser_app.teleop import TeleopSession
from server.viser_app.teleop_snapshot import Snapshot

log = logging.getLogger("vmc.teleop")

IDLE_POLL_S = 0.1


class TeleopLoop:
    """Runs `session.tick` at the control rate in a thread and hands each snapshot to `publish`.

    The session is built in the loop's thread too: the renderer's OpenGL context belongs to the thread that
    created it, so the station must be built where it is stepped and rendered.
    """

    def __init__(
        self,
        make_session: Callable[[], TeleopSession],
        active: Callable[[], bool] = lambda: True,
    ) -> None:
        """`active`: whether to simulate now (with nobody watching and nothing recording, the loop idles)."""
        self._make_session = make_session
        self.publish: Callable[[Snapshot], None] = lambda _snapshot: None
        self.active = active
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._session: TeleopSession | None = None
        self.realtime = True  # False: step as fast as possible (`vmc bench teleop` measures the loop's capacity)
        self.step_s: deque[float] = deque(maxlen=200)  # wall time of tick + publish
        self.latency_s: deque[float] = deque(maxlen=200)  # command received -> its step published
        self.error: BaseException | None = None

    @property
    def session(self) -> TeleopSession:
        if self._session is None:
            raise RuntimeError("start() the loop first")
        return self._session

    def start(self) -> TeleopSession:
        """Build the session in the loop thread and start stepping it (publishing once `publish` is set)."""
        self._thread = threading.Thread(target=self._run, name="teleop-loop", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self.error is not None:
            raise RuntimeError("the teleop session could not be built") from self.error
        return self.session

    def _run(self) -> None:
        try:
            self._session = self._make_session()
        except BaseException as exc:
            self.error = exc
            self._ready.set()
            raise
        self._ready.set()
        try:
            next_at = time.monotonic()
            while not self._stop.is_set():
                if not self.active():
                    self._stop.wait(IDLE_POLL_S)
                    next_at = time.monotonic()
                    continue
                started = time.perf_counter()
                snapshot = self.session.tick()
                self.publish(snapshot)
                done = time.perf_counter()
                self.step_s.append(done - started)
                self.latency_s.extend(done - t for t in snapshot.command_times)
                next_at += self.session.sim.control_dt
                delay = next_at - time.monotonic()
                if delay < 0 or not self.realtime:  # behind real time: do not try to catch up with a burst
                    next_at = time.monotonic()
                    delay = 0.0
                self._stop.wait(delay)
        except BaseException as exc:
            self.error = exc
            log.exception("the teleop loop stopped")
            raise

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        if self._session is not None:
            self._session.close()

    def stats(self) -> dict[str, Any]:
        """Step rate capacity and latency over the last steps."""
        steps = list(self.step_s)
        latency = list(self.latency_s)
        return {
            "steps": len(steps),
            "ms_per_step": round(1000 * float(np.mean(steps)), 1) if steps else None,
            "latency_ms_median": round(1000 * float(np.median(latency)), 1) if latency else None,
        }
