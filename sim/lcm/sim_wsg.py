"""The Schunk WSG 50 behind drake-schunk-driver's LCM interface, without a gripper: every 50 ms of its clock it
takes the newest command, clamps it as the driver does, moves the fingers towards it at the gripper's full speed
and publishes the status. The fingers are kinematic (nothing is in their way); `block_at_mm` makes them stop on an
object as a grasp would, reporting the commanded force."""

from __future__ import annotations

from drake import lcmt_schunk_wsg_command, lcmt_schunk_wsg_status
from pydrake.lcm import DrakeLcm

from sim.lcm import driver_rules as rules


class SimulatedWsgDriver:
    """One driver cycle per `step()`; `width_mm` is the fingers' opening."""

    def __init__(self, lcm: DrakeLcm, width_mm: float = rules.WSG_STROKE_MM, suffix: str = "") -> None:
        self.lcm = lcm
        self.status_channel = rules.channel(rules.WSG_STATUS_CHANNEL, suffix)
        self.width_mm = float(width_mm)
        self.target_mm, self.force_n = 0.0, 0.0  # the driver's zeroed command until one comes
        self.commanded = False
        self.block_at_mm: float | None = None
        self.time_s = 0.0
        self._inbox: list[bytes] = []
        lcm.Subscribe(rules.channel(rules.WSG_COMMAND_CHANNEL, suffix), self._inbox.append)

    def step(self) -> None:
        self.lcm.HandleSubscriptions(0)
        if self._inbox:
            command = lcmt_schunk_wsg_command.decode(self._inbox[-1])
            self._inbox.clear()
            self.target_mm = min(max(float(command.target_position_mm), 0.0), rules.WSG_STROKE_MM)
            self.force_n = min(abs(float(command.force)), rules.WSG_MAX_FORCE_N)
            self.commanded = True
        before = self.width_mm
        if self.commanded:
            reach = rules.WSG_SPEED_MM_S * rules.WSG_PERIOD_S
            self.width_mm += min(max(self.target_mm - self.width_mm, -reach), reach)
        block = self.block_at_mm
        gripping = block is not None and self.target_mm < block and self.width_mm <= block
        if gripping:
            assert block is not None
            self.width_mm = max(self.width_mm, min(before, block))
        self.time_s += rules.WSG_PERIOD_S
        speed = (self.width_mm - before) / rules.WSG_PERIOD_S
        status = lcmt_schunk_wsg_status()
        status.utime = round(self.time_s * 1e6)
        status.actual_position_mm = self.width_mm
        status.actual_speed_mm_per_s = speed
        # The gripper reports the force resisting its motion; the driver signs it by the direction of motion.
        squeezing = gripping and self.width_mm == block
        status.actual_force = (self.force_n if speed > 0 else -self.force_n) if squeezing else 0.0
        self.lcm.Publish(self.status_channel, status.encode())
