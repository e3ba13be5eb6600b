"""Command a Schunk WSG through drake-schunk-driver: widths in metres in, at most one command per driver cycle out.

The driver takes only the newest command of each 50 ms cycle, so the client sends at most 20 a second: a width asked
for sooner waits and goes out with the next cycle (`poll()`), the newest one winning. Widths beyond the stroke and
forces beyond the gripper's are refused, not clamped; a status older than three driver cycles is a fault until
`rearm()`, as on the arm.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from drake import lcmt_schunk_wsg_command, lcmt_schunk_wsg_status
from pydrake.lcm import DrakeLcm

from sim.lcm import driver_rules as rules
from sim.lcm.iiwa_arm import ArmFault

DEFAULT_FORCE_N = 40.0
STALE_STATUS_S = 3 * rules.WSG_PERIOD_S


class WsgGripper:
    """The gripper's side of the LCM link. `clock` (seconds, monotonic) paces the commands and judges the status's
    age; a test passes the simulated driver's clock."""

    def __init__(self, lcm: DrakeLcm, suffix: str = "", clock: Callable[[], float] = time.monotonic) -> None:
        self.lcm = lcm
        self.clock = clock
        self.command_channel = rules.channel(rules.WSG_COMMAND_CHANNEL, suffix)
        self.status_channel = rules.channel(rules.WSG_STATUS_CHANNEL, suffix)
        self.status: lcmt_schunk_wsg_status | None = None
        self.status_at: float | None = None
        self.sent_at: float | None = None
        self.pending: tuple[float, float] | None = None  # (mm, N) waiting for the next cycle
        self.fault: str | None = None
        lcm.Subscribe(self.status_channel, self._on_status)

    def _on_status(self, data: bytes) -> None:
        self.status = lcmt_schunk_wsg_status.decode(data)
        self.status_at = self.clock()

    @property
    def width_m(self) -> float:
        """The fingers' measured opening."""
        if self.status is None:
            raise ArmFault("no status from the gripper driver yet")
        return float(self.status.actual_position_mm) / 1000.0

    def wait_for_status(self, timeout_s: float) -> None:
        """Take in statuses until a fresh one has arrived; TimeoutError when none comes within `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while self.status_at is None or self.clock() - self.status_at > 1.5 * rules.WSG_PERIOD_S:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no status on {self.status_channel} in {timeout_s:g} s")
            self.lcm.HandleSubscriptions(10)

    def command(self, width_m: float, force_n: float = DEFAULT_FORCE_N) -> bool:
        """Ask for `width_m` with at most `force_n`; True when it went out now, False when it waits for the next
        cycle (or for the first status). ValueError for a width or force the gripper cannot do; ArmFault when
        faulted."""
        stroke_m = rules.WSG_STROKE_MM / 1000.0
        if not (math.isfinite(width_m) and 0.0 <= width_m <= stroke_m):
            raise ValueError(f"gripper width {width_m} m is outside the WSG's stroke, 0..{stroke_m} m")
        if not (math.isfinite(force_n) and 0.0 < force_n <= rules.WSG_MAX_FORCE_N):
            raise ValueError(f"gripper force {force_n} N is outside 0..{rules.WSG_MAX_FORCE_N} N")
        self.pending = (1000.0 * width_m, force_n)
        return self.poll()

    def poll(self) -> bool:
        """Take in statuses, fault on a stale one, and send the pending command if a cycle has passed since the
        last; True when one went out."""
        self.lcm.HandleSubscriptions(0)
        if self.fault is not None:
            raise ArmFault(self.fault)
        if self.status_at is None:
            return False
        now = self.clock()
        if now - self.status_at > STALE_STATUS_S:
            self.fault = f"gripper status {1000 * (now - self.status_at):.0f} ms old: stopped commanding"
            raise ArmFault(self.fault)
        if self.pending is None or (self.sent_at is not None and now - self.sent_at < rules.WSG_PERIOD_S - 1e-6):
            return False
        message = lcmt_schunk_wsg_command()
        message.utime = round(now * 1e6)
        message.target_position_mm, message.force = self.pending
        self.lcm.Publish(self.command_channel, message.encode())
        self.sent_at, self.pending = now, None
        return True

    def rearm(self) -> None:
        """Clear a fault once the status is fresh again."""
        self.fault = None
        self.lcm.HandleSubscriptions(0)
        if self.status_at is None or self.clock() - self.status_at > STALE_STATUS_S:
            self.fault = "no fresh gripper status: cannot re-arm"
            raise ArmFault(self.fault)
