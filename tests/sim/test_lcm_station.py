"""The real station's interface over LCM, against the simulated drivers in this process (`memq://`): actions move
the measured hand as they move the simulated one, through the same clamps and differential IK, without a command
the drivers refuse; observations and recorded frames carry no ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.lcm import DrakeLcm

from sim.lcm import driver_rules as rules
from sim.lcm.iiwa_arm import IiwaArm
from sim.lcm.sim_driver import SimulatedIiwaDriver
from sim.lcm.sim_wsg import SimulatedWsgDriver
from sim.lcm.station import LcmStation
from sim.lcm.wsg_gripper import WsgGripper
from sim.recorder import GROUND_TRUTH, step_frame
from sim.scenario import scenario_for_task
from sim.simulation import NoGroundTruthError

PER_GRIPPER_CYCLE = round(rules.WSG_PERIOD_S / rules.STATUS_PERIOD_S)


class Rig:
    """Both simulated drivers, stepped one arm cycle at a time by the station itself."""

    def __init__(self) -> None:
        scenario = scenario_for_task("reach_t", render=False)
        self.lcm = DrakeLcm("memq://")
        self.driver = SimulatedIiwaDriver(self.lcm, np.deg2rad(scenario.q0_deg))
        self.wsg = SimulatedWsgDriver(self.lcm, width_mm=50.0)
        clock = lambda: self.driver.time_s  # noqa: E731
        self.cycle = 0
        self.station = LcmStation(
            scenario, self.lcm, IiwaArm(self.lcm, clock=clock), WsgGripper(self.lcm, clock=clock), self.next_cycle
        )

    def next_cycle(self) -> None:
        self.driver.step()
        self.cycle += 1
        if self.cycle % PER_GRIPPER_CYCLE == 0:
            self.wsg.step()
        self.lcm.HandleSubscriptions(0)


@pytest.fixture(scope="module")
def rig() -> Rig:
    rig = Rig()
    for _ in range(round(0.4 / rules.STATUS_PERIOD_S)):  # the drivers' first statuses, past the start guard
        rig.next_cycle()
    rig.station.start()
    return rig


def test_setpoints_move_the_measured_hand_through_the_clamps_and_the_ik(rig: Rig) -> None:
    """As teleop drives it: a setpoint 2 cm ahead at each control step (a farther one is clamped to 2 cm), the hand
    measured through the driver reaches the goal on the straight line the differential IK keeps."""
    from pydrake.math import RigidTransform

    station = rig.station
    start = station.hand_pose()
    goal = start.translation() + np.array([0.08, -0.04, 0.0])
    path = []
    for _ in range(12):
        station.command_setpoint(RigidTransform(start.rotation(), goal), 0.05)
        station.advance()
        path.append(station.hand_pose().translation())
    farther = RigidTransform(start.rotation(), goal + np.array([0.03, 0, 0]))
    assert station.command_setpoint(farther, 0.05) is True  # more than 2 cm from the hand: clamped
    station.command_setpoint(RigidTransform(start.rotation(), goal), 0.05)
    for _ in range(5):
        station.advance()
    np.testing.assert_allclose(station.hand_pose().translation(), goal, atol=0.001)
    line = (goal - start.translation()) / np.linalg.norm(goal - start.translation())
    off_line = [np.linalg.norm(np.cross(p - start.translation(), line)) for p in path]
    assert max(off_line) < 0.005  # the driver tracks its commands a few millimetres behind while moving
    assert rig.driver.aborted is None  # nothing the driver refused


def test_the_gripper_width_follows_the_action(rig: Rig) -> None:
    station = rig.station
    for _ in range(5):
        station.step(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.08]), render=False)
    assert station.gripper_width() == pytest.approx(0.08, abs=1e-6)
    assert rig.wsg.target_mm == pytest.approx(80.0)


def test_observations_and_recorded_frames_carry_no_ground_truth(rig: Rig) -> None:
    obs = rig.station.observe(render=False)
    assert obs.X_WO is None
    with pytest.raises(NoGroundTruthError, match="real robot"):
        obs.object_pose()
    frame = step_frame(obs, rig.station.X_WE_cmd, rig.station.width_cmd, [], "plate")
    assert not any(key.startswith(GROUND_TRUTH) for key in frame)
    np.testing.assert_allclose(frame["q"], rig.driver.q)
