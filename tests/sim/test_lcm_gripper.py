"""The WSG over LCM, against the simulated driver in this process (`memq://`): the client never sends more than one
command per driver cycle, refuses what the gripper cannot do, and faults on a stale status."""

from __future__ import annotations

import math

import pytest
from drake import lcmt_schunk_wsg_command
from pydrake.lcm import DrakeLcm

from sim.lcm import driver_rules as rules
from sim.lcm.iiwa_arm import ArmFault
from sim.lcm.sim_wsg import SimulatedWsgDriver
from sim.lcm.wsg_gripper import WsgGripper


class Link:
    """The driver, the client on the driver's clock, and every command that went over the bus."""

    def __init__(self) -> None:
        self.lcm = DrakeLcm("memq://")
        self.driver = SimulatedWsgDriver(self.lcm, width_mm=100.0)
        self.gripper = WsgGripper(self.lcm, clock=lambda: self.driver.time_s)
        self.sent: list[lcmt_schunk_wsg_command] = []
        self.lcm.Subscribe(rules.WSG_COMMAND_CHANNEL, self._on_command)

    def _on_command(self, data: bytes) -> None:
        self.sent.append(lcmt_schunk_wsg_command.decode(data))

    def cycles(self, n: int) -> None:
        for _ in range(n):
            self.driver.step()
            self.gripper.poll()
        self.lcm.HandleSubscriptions(0)  # deliver what went out


@pytest.fixture
def link() -> Link:
    return Link()


def test_nothing_is_sent_before_the_first_status_and_then_the_width_is_reached(link: Link) -> None:
    assert link.gripper.command(0.05) is False  # no status yet
    link.lcm.HandleSubscriptions(0)
    assert link.sent == []
    link.cycles(1)
    assert [(c.target_position_mm, c.force) for c in link.sent] == [(50.0, 40.0)]
    link.cycles(3)  # 50 mm at 420 mm/s: two cycles
    assert link.gripper.width_m == pytest.approx(0.05)


def test_at_most_one_command_goes_out_per_driver_cycle_and_the_newest_wins(link: Link) -> None:
    link.cycles(1)
    assert link.gripper.command(0.08) is True
    for width in (0.07, 0.06, 0.03):  # within the same 50 ms
        assert link.gripper.command(width) is False
    link.lcm.HandleSubscriptions(0)
    assert len(link.sent) == 1
    link.cycles(4)
    assert [c.target_position_mm for c in link.sent] == [80.0, 30.0]
    assert link.gripper.width_m == pytest.approx(0.03)


@pytest.mark.parametrize(("width", "force"), [(0.2, 40.0), (-0.01, 40.0), (math.nan, 40.0), (0.05, 0.0), (0.05, 120.0)])
def test_a_width_or_force_the_gripper_cannot_do_is_refused(link: Link, width: float, force: float) -> None:
    link.cycles(1)
    with pytest.raises(ValueError, match="outside"):
        link.gripper.command(width, force)
    link.cycles(2)
    assert link.sent == [] and link.driver.width_mm == 100.0  # nothing went out, nothing moved


def test_a_grasp_stops_the_fingers_on_the_object_and_reports_the_force(link: Link) -> None:
    link.driver.block_at_mm = 62.0
    link.cycles(1)
    link.gripper.command(0.0, force_n=30.0)
    link.cycles(4)
    assert link.gripper.width_m == pytest.approx(0.062)
    assert link.gripper.status is not None and abs(link.gripper.status.actual_force) == pytest.approx(30.0)


def test_a_stale_status_faults_the_gripper_until_it_is_rearmed(link: Link) -> None:
    link.cycles(2)
    link.driver.time_s += 0.5  # the driver's clock runs on without a status: a stalled driver
    with pytest.raises(ArmFault, match="ms old"):
        link.gripper.command(0.02)
    link.lcm.HandleSubscriptions(0)
    assert link.sent == []
    link.driver.step()  # a status again, but the fault stays until re-armed
    with pytest.raises(ArmFault):
        link.gripper.command(0.02)
    link.gripper.rearm()
    assert link.gripper.command(0.02) is True
