"""The arm over LCM, against the simulated driver in this process (`memq://`): the driver behaves as Drake's iiwa
driver does, and the client never gives it a command it would refuse or one that is unsafe."""

from __future__ import annotations

import numpy as np
import pytest
from drake import lcmt_iiwa_command
from pydrake.lcm import DrakeLcm

from sim.lcm import driver_rules as rules
from sim.lcm.iiwa_arm import FIRST_COMMAND_WAIT_S, ArmFault, IiwaArm
from sim.lcm.sim_driver import SimulatedIiwaDriver

Q0 = np.deg2rad([0.0, 40.0, 0.0, -80.0, 0.0, 60.0, 0.0])
CYCLES_PER_S = round(1 / rules.STATUS_PERIOD_S)


@pytest.fixture
def link() -> tuple[SimulatedIiwaDriver, IiwaArm]:
    lcm = DrakeLcm("memq://")
    driver = SimulatedIiwaDriver(lcm, Q0)
    return driver, IiwaArm(lcm, speed_fraction=0.5, clock=lambda: driver.time_s)


def _run(driver: SimulatedIiwaDriver, arm: IiwaArm, target: np.ndarray, seconds: float) -> list[np.ndarray | None]:
    sent = []
    for _ in range(round(seconds * CYCLES_PER_S)):
        driver.step()
        sent.append(arm.command(target))
    return sent


def _raw_command(lcm: DrakeLcm, q: np.ndarray) -> None:
    message = lcmt_iiwa_command()
    message.num_joints, message.joint_position, message.num_torques, message.joint_torque = 7, list(q), 0, []
    lcm.Publish(rules.COMMAND_CHANNEL, message.encode())


def test_the_client_waits_for_the_driver_then_starts_where_the_arm_is(
    link: tuple[SimulatedIiwaDriver, IiwaArm],
) -> None:
    driver, arm = link
    assert arm.command(Q0 + 0.1) is None  # no status yet: nothing is sent
    sent = _run(driver, arm, Q0, 1.0)
    waited = sum(s is None for s in sent)
    assert waited * rules.STATUS_PERIOD_S >= FIRST_COMMAND_WAIT_S  # past the driver's 0.25 s guard
    first = next(s for s in sent if s is not None)
    np.testing.assert_allclose(first, Q0, atol=1e-6)  # seeded from the measured position
    assert driver.aborted is None


def test_a_command_within_the_guard_time_aborts_the_simulated_driver() -> None:
    lcm = DrakeLcm("memq://")
    driver = SimulatedIiwaDriver(lcm, Q0)
    driver.step()  # first status
    _raw_command(lcm, Q0)
    driver.step()
    assert driver.aborted == "first command received within guard time"
    time_before = driver.time_s
    driver.step()
    assert driver.time_s == time_before  # an aborted driver publishes and moves no more


def test_a_jump_the_arm_cannot_make_in_one_cycle_aborts_the_simulated_driver() -> None:
    lcm = DrakeLcm("memq://")
    driver = SimulatedIiwaDriver(lcm, Q0)
    for _ in range(round(0.3 * CYCLES_PER_S)):
        driver.step()
    _raw_command(lcm, Q0 + np.deg2rad([0, 0, 0, 0, 0, 0, 5.0]))  # 5 degrees in 5 ms: 1000 degrees/s
    driver.step()
    assert driver.aborted is not None and "one cycle" in driver.aborted


def test_the_client_moves_each_joint_at_its_speed_fraction_and_the_arm_follows(
    link: tuple[SimulatedIiwaDriver, IiwaArm],
) -> None:
    driver, arm = link
    target = Q0 + np.deg2rad([30.0, -20.0, 25.0, 20.0, -40.0, 30.0, 45.0])
    sent = [s for s in _run(driver, arm, target, 1.5) if s is not None]
    steps = np.abs(np.diff(np.stack(sent), axis=0))
    assert np.all(steps <= 0.5 * rules.JOINT_VELOCITY_LIMITS_RAD_S * rules.STATUS_PERIOD_S + 1e-12)
    _run(driver, arm, target, 1.0)
    np.testing.assert_allclose(arm.setpoint, target, atol=1e-9)  # reached, one step at a time
    np.testing.assert_allclose(driver.q, target, atol=np.deg2rad(0.5))  # the simulated arm tracks it
    assert driver.aborted is None


def test_commands_stay_a_degree_inside_the_joint_limits(link: tuple[SimulatedIiwaDriver, IiwaArm]) -> None:
    driver, arm = link
    beyond = Q0.copy()
    beyond[6] = np.deg2rad(180.0)  # joint 7's limit is 175 degrees
    _run(driver, arm, beyond, 3.0)
    assert arm.setpoint is not None
    assert np.rad2deg(arm.setpoint[6]) == pytest.approx(174.0)
    assert driver.aborted is None


def test_a_stale_status_faults_the_arm_until_it_is_rearmed(link: tuple[SimulatedIiwaDriver, IiwaArm]) -> None:
    driver, arm = link
    _run(driver, arm, Q0, 0.5)
    driver.stall(0.1)
    with pytest.raises(ArmFault, match="ms old"):
        _run(driver, arm, Q0 + 0.1, 0.1)
    with pytest.raises(ArmFault, match="no fresh status"):
        arm.rearm()  # still stalled
    for _ in range(40):
        driver.step()  # the status comes back, but the fault stays: nothing is commanded
        with pytest.raises(ArmFault):
            arm.command(Q0 + 0.1)
    settled = driver.q
    np.testing.assert_allclose(arm.measured, settled, atol=1e-9)
    arm.rearm()
    sent = arm.command(Q0 + 0.1)
    assert sent is not None  # from where the arm is, one limited step
    step = np.clip(Q0 + 0.1 - settled, -arm.max_step_rad, arm.max_step_rad)
    np.testing.assert_allclose(sent, settled + step, atol=1e-9)


def test_an_external_torque_past_half_the_drivers_limit_faults_the_arm(
    link: tuple[SimulatedIiwaDriver, IiwaArm],
) -> None:
    driver, arm = link
    _run(driver, arm, Q0, 0.5)
    torque = np.zeros(7)
    torque[3] = 0.6 * rules.EXTERNAL_TORQUE_LIMITS_NM[3]  # past the client's half, short of the driver's own limit
    driver.report_external_torque(torque)
    driver.step()
    with pytest.raises(ArmFault, match="joint 4"):
        arm.command(Q0)
    assert driver.aborted is None  # the client stopped before the driver had to
    driver.report_external_torque(np.zeros(7))
    driver.step()
    arm.rearm()
    assert arm.command(Q0) is not None


def test_a_driver_that_stops_talking_faults_the_arm_and_one_never_heard_is_not_running(
    link: tuple[SimulatedIiwaDriver, IiwaArm],
) -> None:
    driver, arm = link
    with pytest.raises(TimeoutError, match=r"no status on IIWA_STATUS in 0\.05 s"):
        arm.wait_for_next_status(timeout_s=0.05)  # no driver has spoken: nothing to fault, it is not running
    assert arm.fault is None
    driver.step()
    arm.wait_for_next_status(timeout_s=0.05)
    with pytest.raises(ArmFault, match=r"no status on IIWA_STATUS for 0\.05 s"):
        arm.wait_for_next_status(timeout_s=0.05)  # it spoke, then went silent (a crashed or paused driver)
    with pytest.raises(ArmFault):
        arm.hold()  # faulted until re-armed: nothing is sent
    for _ in range(round(0.3 * CYCLES_PER_S)):  # talking again, past its first-command guard
        driver.step()
    arm.rearm()
    assert arm.fault is None and arm.hold() is not None
