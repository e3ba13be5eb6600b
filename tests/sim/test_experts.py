"""The scripted experts in the real station (Drake, no cameras): each task's expert succeeds on train
configurations with the task's disturbances on, finishes before the time limit, and the disturbances really move
the object. The >= 95% rate over 50 configurations is measured offline, not here (too slow for CI)."""

from __future__ import annotations

import numpy as np
import pytest

from sim.episodes import run_episode
from sim.experts import Controller, PushPlateExpert, expert_for
from sim.scenario import Scenario, scenario_for_task
from sim.simulation import Observation, StationSim
from sim.task_runtime import configurations

EPISODES = {"reach_t": 3, "reach_tr": 3, "push_box": 5, "push_plate": 5}


class Recorder:
    """Wraps a controller and keeps every observation it saw and action it chose."""

    uses_images = False

    def __init__(self, inner: Controller) -> None:
        self.inner = inner
        self.seen: list[tuple[Observation, np.ndarray]] = []

    @property
    def done(self) -> bool:
        return self.inner.done

    def reset(self) -> None:
        self.inner.reset()

    def select_action(self, obs: Observation) -> np.ndarray:
        action = self.inner.select_action(obs)
        self.seen.append((obs, action))
        return action


@pytest.mark.parametrize("task", list(EPISODES))
def test_the_expert_succeeds_on_train_configurations(task: str) -> None:
    scenario = scenario_for_task(task, render=False)
    if task.startswith("push"):
        assert scenario.task.disturbances.enabled
    sim = StationSim(scenario)
    expert = expert_for(scenario.task, scenario.object_nominal_W)
    for i, config in enumerate(configurations(scenario.task, "train", seed=0, count=EPISODES[task])):
        result = run_episode(sim, config, expert, seed=i)
        assert result.outcome.success, f"{task} episode {i} ({config}): {result.outcome.detail}"
        assert result.termination == "expert_done", f"{task} episode {i} ran to the time limit"


def test_the_plate_expert_is_static_state_feedback() -> None:
    # The same observation gives the same action, whatever the expert saw before: a fresh expert replays it. The
    # one thing it keeps is the hand's start pose (where it returns once the plate is there), the same in every
    # episode: the fresh expert sees the first step first, as in any episode.
    scenario = scenario_for_task("push_plate", render=False)
    recorder = Recorder(PushPlateExpert(scenario.task, scenario.object_nominal_W))
    config = configurations(scenario.task, "train", seed=0, count=1)[0]
    result = run_episode(StationSim(scenario), config, recorder, seed=0)
    assert result.outcome.success and len(recorder.seen) > 20
    fresh = PushPlateExpert(scenario.task, scenario.object_nominal_W)
    fresh.select_action(recorder.seen[0][0])
    for obs, action in recorder.seen[::-1]:
        np.testing.assert_allclose(fresh.select_action(obs), action, atol=1e-12)


def _pushed_often(scenario: Scenario, enabled: bool) -> Scenario:
    # The task's own push strength, but often and early: the expert's hand is still on its way over then.
    pushes = scenario.task.disturbances.model_copy(
        update={"enabled": enabled, "probability_per_s": 4.0, "active_until_fraction": 1.0}
    )
    task = scenario.task.model_copy(update={"disturbances": pushes, "time_limit_s": 1.5})
    return scenario.model_copy(update={"task": task})


@pytest.mark.parametrize("task", ["push_box", "push_plate"])
def test_disturbances_move_the_object(task: str) -> None:
    base = scenario_for_task(task, render=False)
    config = configurations(base.task, "train", seed=0, count=1)[0]
    final = {}
    for enabled in (False, True):
        scenario = _pushed_often(base, enabled)
        sim = StationSim(scenario)
        result = run_episode(sim, config, expert_for(scenario.task, scenario.object_nominal_W), seed=3)
        assert bool(result.pushes) == enabled
        final[enabled] = sim.object_pose().translation()
    start = StationSim(base).object_pose_for(config).translation()
    assert np.linalg.norm(final[False][:2] - start[:2]) < 1e-3  # untouched without pushes
    assert np.linalg.norm(final[True][:2] - final[False][:2]) > 0.01


class DoneAtOnce:
    """Holds the hand still and says it is done from the first step."""

    uses_images = False
    done = True

    def reset(self) -> None:
        pass

    def select_action(self, obs: Observation) -> np.ndarray:
        return np.zeros(7)


def test_an_episode_run_to_the_time_limit_is_pushed_whatever_the_controller_says() -> None:
    """An evaluation (and the expert run as one) is pushed through the whole disturbance window even once the
    controller says it is done; a demonstration that stops when done gets no push after that."""
    base = scenario_for_task("push_plate", render=False)
    pushes = base.task.disturbances.model_copy(update={"probability_per_s": 20.0, "active_until_fraction": 0.6})
    task = base.task.model_copy(update={"disturbances": pushes, "time_limit_s": 2.0})
    scenario = base.model_copy(update={"task": task})
    config = configurations(scenario.task, "train", seed=0, count=1)[0]
    evaluated = run_episode(StationSim(scenario), config, DoneAtOnce(), seed=0, stop_when_done=False)
    assert evaluated.pushes and all(p.start_s < 0.6 * 2.0 for p in evaluated.pushes)
    demonstrated = run_episode(StationSim(scenario), config, DoneAtOnce(), seed=0, hold_after_done_s=1.0)
    assert not demonstrated.pushes and demonstrated.termination == "expert_done"


def test_the_box_expert_holds_still_after_its_retreat() -> None:
    """Run as a policy is evaluated (never stopped when done), the box expert ends its retreat and holds there
    instead of backing off to the workspace's edge; the box stays a success."""
    scenario = scenario_for_task("push_box", render=False)
    task = scenario.task.model_copy(
        update={"disturbances": scenario.task.disturbances.model_copy(update={"enabled": False})}
    )
    scenario = scenario.model_copy(update={"task": task})
    config = configurations(scenario.task, "train", seed=0, count=1)[0]
    recorder = Recorder(expert_for(scenario.task, scenario.object_nominal_W))
    result = run_episode(StationSim(scenario), config, recorder, seed=0, stop_when_done=False)
    assert result.outcome.success and result.termination == "time_limit"
    hands = np.array([obs.X_WE.translation() for obs, _ in recorder.seen[-30:]])
    assert np.ptp(hands, axis=0).max() < 0.005, "the hand keeps moving after the retreat"


def test_the_plate_expert_returns_the_hand_to_its_start_once_the_plate_is_there() -> None:
    """Once the plate is on the goal the hand goes back to where every episode starts and holds there, so a plate
    pushed away afterwards is pushed back from a state every demonstration begins in."""
    scenario = scenario_for_task("push_plate", render=False)
    task = scenario.task.model_copy(
        update={"disturbances": scenario.task.disturbances.model_copy(update={"enabled": False})}
    )
    scenario = scenario.model_copy(update={"task": task})
    config = configurations(scenario.task, "train", seed=0, count=1)[0]
    recorder = Recorder(expert_for(scenario.task, scenario.object_nominal_W))
    result = run_episode(StationSim(scenario), config, recorder, seed=0, stop_when_done=False)
    assert result.outcome.success
    start = recorder.seen[0][0].X_WE
    last = recorder.seen[-1][0].X_WE
    assert np.linalg.norm(last.translation() - start.translation()) < 0.01
    assert np.rad2deg((start.rotation().inverse() @ last.rotation()).ToAngleAxis().angle()) < 2.0
    lowest_after_goal = min(
        obs.X_WE.translation()[2] for obs, _ in recorder.seen[-30:]
    )  # it held there, high above the plate
    assert lowest_after_goal > 0.2
