"""Command an iiwa through Drake's LCM driver without ever giving it a command it would refuse or one that is unsafe.

The rules (drake-iiwa-driver's and the project's own): never command before the first status, nor within 0.3 s of
it (the driver aborts on a command within 0.25 s); seed the first command from `joint_position_measured`; move each
joint at most its velocity limit times a speed fraction per status period from the position the driver reports it
holds, and stay 1 degree inside the joint limits; holding means sending the held setpoint again; a status older
than 50 ms, or an external torque beyond half the driver's limits, is a fault: nothing is commanded until
`rearm()`.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from drake import lcmt_iiwa_command, lcmt_iiwa_status
from pydrake.lcm import DrakeLcm

from sim.lcm import driver_rules as rules

FIRST_COMMAND_WAIT_S = 0.3
STALE_STATUS_S = 0.05
TORQUE_FRACTION = 0.5  # a fault at half the driver's own external-torque limits


class ArmFault(RuntimeError):
    """The arm is not being commanded: why, until `IiwaArm.rearm()`."""


class IiwaArm:
    """The arm's side of the LCM link: status in, safe joint commands out.

    `clock` (seconds, monotonic) judges the status's age and the wait after the first status; a test passes the
    simulated driver's clock.
    """

    def __init__(
        self,
        lcm: DrakeLcm,
        speed_fraction: float = 0.5,
        suffix: str = "",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0.0 < speed_fraction <= 1.0:
            raise ValueError(f"speed_fraction must be in (0, 1], got {speed_fraction}")
        self.lcm = lcm
        self.clock = clock
        self.speed_fraction = speed_fraction
        self.command_channel = rules.channel(rules.COMMAND_CHANNEL, suffix)
        self.status_channel = rules.channel(rules.STATUS_CHANNEL, suffix)
        self.max_step_rad = rules.JOINT_VELOCITY_LIMITS_RAD_S * speed_fraction * rules.STATUS_PERIOD_S
        self.status: lcmt_iiwa_status | None = None
        self.status_at: float | None = None
        self.first_status_at: float | None = None
        self.setpoint: np.ndarray | None = None
        self.fault: str | None = None
        lcm.Subscribe(self.status_channel, self._on_status)

    def _on_status(self, data: bytes) -> None:
        self.status = lcmt_iiwa_status.decode(data)
        self.status_at = self.clock()
        if self.first_status_at is None:
            self.first_status_at = self.status_at

    @property
    def measured(self) -> np.ndarray:
        if self.status is None:
            raise ArmFault("no status from the driver yet")
        return np.asarray(self.status.joint_position_measured, float)

    def poll(self) -> None:
        """Take in the statuses that arrived, and fault on what they say."""
        self.lcm.HandleSubscriptions(0)
        if self.status is not None and self.fault is None:
            torque = np.abs(np.asarray(self.status.joint_torque_external, float))
            if np.any(torque > TORQUE_FRACTION * rules.EXTERNAL_TORQUE_LIMITS_NM):
                joint = int(np.argmax(torque / rules.EXTERNAL_TORQUE_LIMITS_NM))
                self.fault = f"external torque {torque[joint]:.1f} Nm on joint {joint + 1}: stopped"

    def wait_for_status(self, timeout_s: float) -> None:
        """Take in statuses until one has just arrived (after a pause of this process's own, say); TimeoutError
        when none comes within `timeout_s` (seconds of `time.monotonic`)."""
        deadline = time.monotonic() + timeout_s
        while self.status_at is None or self.clock() - self.status_at > 2 * rules.STATUS_PERIOD_S:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no status on {self.status_channel} in {timeout_s:g} s")
            self.lcm.HandleSubscriptions(10)

    def command(self, q_target: np.ndarray) -> np.ndarray | None:
        """One step towards `q_target`; returns the command sent, or None while it must still wait for the driver.
        Raises ArmFault when the arm is faulted (a stale status faults it here)."""
        self.poll()
        if self.fault is not None:
            raise ArmFault(self.fault)
        if self.status_at is None or self.first_status_at is None:
            return None  # never before the first status
        now = self.clock()
        if now - self.status_at > STALE_STATUS_S:
            self.fault = f"status {1000 * (now - self.status_at):.0f} ms old: stopped commanding"
            raise ArmFault(self.fault)
        if now - self.first_status_at < FIRST_COMMAND_WAIT_S:
            return None
        # One step from where the driver is: the measured position for the first command, then the position the
        # driver reports it was commanded (it takes only the newest command of a cycle, so a step from the last one
        # sent could add up to more than the joint may move in a cycle).
        assert self.status is not None
        base = self.measured if self.setpoint is None else np.asarray(self.status.joint_position_commanded, float)
        step = np.clip(np.asarray(q_target, float) - base, -self.max_step_rad, self.max_step_rad)
        self.setpoint = rules.clamp_to_limits(base + step)
        message = lcmt_iiwa_command()
        message.utime = round(now * 1e6)
        message.num_joints = rules.JOINTS
        message.joint_position = self.setpoint.tolist()
        message.num_torques = 0
        message.joint_torque = []
        self.lcm.Publish(self.command_channel, message.encode())
        return self.setpoint.copy()

    def hold(self) -> np.ndarray | None:
        """Send the held setpoint again (the measured position before anything was commanded)."""
        return self.command(self.setpoint if self.setpoint is not None else self.measured)

    def wait_for_next_status(self, timeout_s: float = rules.STATUS_TIMEOUT_S) -> None:
        """Take in LCM messages (whatever else arrives too: the gripper's status, the cameras' images) until the next
        arm status. None in `timeout_s`: TimeoutError naming the channel when the driver was never heard (it is not
        running), and a fault (ArmFault, until re-armed) when it had been: a driver that stops talking mid-run."""
        before = self.status_at
        deadline = time.monotonic() + timeout_s
        while self.status_at == before:
            if time.monotonic() > deadline:
                if before is None:
                    raise TimeoutError(f"no status on {self.status_channel} in {timeout_s:g} s")
                self.fault = f"no status on {self.status_channel} for {timeout_s:g} s: stopped commanding"
                raise ArmFault(self.fault)
            self.lcm.HandleSubscriptions(10)

    def rearm(self) -> None:
        """Clear a fault once the status is fresh and within limits again; the next command starts from the
        measured position."""
        self.fault = None
        self.poll()
        if self.fault is not None:
            raise ArmFault(self.fault)
        if self.status_at is None or self.clock() - self.status_at > STALE_STATUS_S:
            self.fault = "no fresh status: cannot re-arm"
            raise ArmFault(self.fault)
        self.setpoint = None
