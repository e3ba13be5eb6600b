"""VMC_ROBOT: teleop drives the simulation by default and the real station over LCM when asked; with no driver on
the bus the station says so at once instead of commanding into nothing."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from server.robot_station import robot_factory
from server.settings import Settings
from sim.lcm.station import LcmStation
from sim.scenario import scenario_for_task
from sim.simulation import StationSim
from sim.task_runtime import ObjectConfig


def test_the_simulation_is_the_default() -> None:
    assert robot_factory(Settings()) is StationSim


def test_the_lcm_robot_without_drivers_says_what_is_missing() -> None:
    settings = Settings(robot="lcm", lcm_url="memq://", cameras="none")
    robot = robot_factory(settings)(scenario_for_task("reach_t", render=False))
    assert isinstance(robot, LcmStation) and not robot.simulated
    with pytest.raises(TimeoutError, match="no status on IIWA_STATUS"):
        robot.reset(ObjectConfig(0.0, 0.0, 0.0))


def test_an_unknown_robot_is_refused() -> None:
    with pytest.raises(ValidationError, match="robot"):
        Settings(robot="kuka")
