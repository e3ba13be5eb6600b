"""The expert's setpoint gain: how far its setpoint moves when the object or the hand moves a little."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.math import RigidTransform

from sim.commands import action_from_setpoint
from sim.expert_check import expert_as_policy
from sim.expert_gains import Visit, VisitRecorder, setpoint_gains, visit_gains
from sim.scenario import ControllerConfig, scenario_for_task
from sim.simulation import Observation

NOMINAL = np.array([0.55, 0.0, 0.05])
UP = np.array([0.0, 0.0, 0.01])


class Follower:
    """Asks for a setpoint 1 cm above `NOMINAL + gain * (object - NOMINAL)`, or for a fixed one (gain None)."""

    done = False
    uses_images = False

    def __init__(self, gain: float | None) -> None:
        self.gain = gain
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def select_action(self, obs: Observation) -> np.ndarray:
        self.calls += 1
        target = NOMINAL if self.gain is None else NOMINAL + self.gain * (obs.object_pose().translation() - NOMINAL)
        return action_from_setpoint(obs.X_WE, RigidTransform(obs.X_WE.rotation(), target + UP), 0.0)


def _obs() -> Observation:
    hand = RigidTransform(NOMINAL + 1.2 * UP)
    return Observation(0.0, np.zeros(7), 0.0, hand, np.zeros(13), RigidTransform(NOMINAL))


@pytest.mark.parametrize(("gain", "object_gain", "hand_gain"), [(1.0, 1.0, 0.0), (3.0, 3.0, 0.0), (None, 0.0, 0.0)])
def test_a_setpoint_that_follows_the_object_has_its_gain(
    gain: float | None, object_gain: float, hand_gain: float
) -> None:
    measured = visit_gains(Visit(Follower(gain), _obs()), ControllerConfig(), np.random.default_rng(0))
    assert measured == pytest.approx((object_gain, hand_gain), abs=1e-6)


def test_a_clamped_setpoint_moves_with_the_hand() -> None:
    far = Observation(0.0, np.zeros(7), 0.0, RigidTransform(NOMINAL + 30 * UP), np.zeros(13), RigidTransform(NOMINAL))
    object_gain, hand_gain = visit_gains(Visit(Follower(1.0), far), ControllerConfig(), np.random.default_rng(0))
    # 29 cm away the 2 cm step limit leaves the setpoint hand-relative: along the line it moves with the hand,
    # across it 2/29 less
    assert hand_gain == pytest.approx(1.0, abs=0.1)
    assert object_gain < 0.2


def test_the_probes_leave_the_expert_as_it_was() -> None:
    expert = Follower(1.0)
    recorder = VisitRecorder(expert, every=2)
    for _ in range(5):
        recorder.select_action(_obs())
    assert expert.calls == 5 and len(recorder.visits) == 3
    gains = setpoint_gains(recorder.visits, ControllerConfig())
    assert expert.calls == 5  # every probe ran on a copy
    assert gains.states == 3 and gains.object_median == pytest.approx(1.0)
    with pytest.raises(ValueError, match="no visited states"):
        setpoint_gains([], ControllerConfig())
    with pytest.raises(ValueError, match="every must be at least 1"):
        VisitRecorder(expert, every=0)


def test_the_reach_expert_follows_the_box_on_the_states_it_visits() -> None:
    scenario = scenario_for_task("reach_t", render=False)
    task = scenario.task.model_copy(update={"time_limit_s": 2.0})
    visits: list[Visit] = []
    expert_as_policy(scenario.model_copy(update={"task": task}), seed=1000, count=1, visits=visits, every=2)
    assert len(visits) == 10
    gains = setpoint_gains(visits, scenario.controller)
    assert gains.object_median == pytest.approx(1.0, abs=0.05) and gains.object_share_over_2 == 0.0
