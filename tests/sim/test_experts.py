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


def plate_observation(hand: np.ndarray, plate: np.ndarray, yaw: float = 0.0) -> Observation:
    """What the plate expert sees with the hand pointing down at `hand` (turned by `yaw`) and the plate at `plate`."""
    from pydrake.math import RigidTransform

    from sim.experts import down_pose

    return Observation(
        time_s=0.0,
        q=np.zeros(7),
        gripper_width_m=0.0,
        X_WE=down_pose(hand, yaw),
        o_robot=np.zeros(13),
        X_WO=RigidTransform([*plate, 0.01]),
    )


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
    # The same observation gives the same action, whatever the expert saw before: a fresh expert replays it.
    scenario = scenario_for_task("push_plate", render=False)
    recorder = Recorder(PushPlateExpert(scenario.task, scenario.object_nominal_W))
    config = configurations(scenario.task, "train", seed=0, count=1)[0]
    result = run_episode(StationSim(scenario), config, recorder, seed=0)
    assert result.outcome.success and len(recorder.seen) > 20
    fresh = PushPlateExpert(scenario.task, scenario.object_nominal_W)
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


def test_the_plate_experts_action_is_a_continuous_function_of_the_state() -> None:
    """Nearby states get nearby actions, everywhere round the plate: a cloned policy has no decision boundary to
    average across (a region switch made one hover just off it, or push the plate away after reaching the goal)."""

    from sim.experts import PUSH_HEIGHT_M

    scenario = scenario_for_task("push_plate", render=False)
    expert = PushPlateExpert(scenario.task, scenario.object_nominal_W)
    goal = expert.goal
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(400):
        plate = goal + rng.uniform(-0.15, 0.15, 2)
        angle, radius = rng.uniform(-np.pi, np.pi), rng.uniform(0.13, 0.2)
        hand = np.array([*(plate + radius * np.array([np.cos(angle), np.sin(angle)])), PUSH_HEIGHT_M])
        back = -(goal - plate) / np.linalg.norm(goal - plate)
        if float(np.dot(back, hand[:2] - plate)) < -0.98 * radius:
            continue  # right in front of the plate either way round is as good: the one place it must choose
        yaw = rng.uniform(-1.0, 1.0)
        nudge = rng.normal(0.0, 1.0, 3) * np.array([1.0, 1.0, 0.2])
        nudge *= 0.001 / np.linalg.norm(nudge)  # 1 mm away
        actions = []
        for h in (hand, hand + nudge):
            obs = plate_observation(h, plate, yaw)
            expert.reset()
            actions.append(expert.select_action(obs))
        worst = max(worst, float(np.linalg.norm(actions[0][:3] - actions[1][:3])))
    assert worst < 0.006, f"a 1 mm change of the hand moved the commanded step by {worst * 1000:.1f} mm"


def test_the_plate_expert_holds_with_the_hand_lifted_over_the_plate_and_pushes_with_it_down() -> None:
    """At the goal the hand lifts off the rim, backs away and, once up, moves in over the plate; a plate 2 cm off is
    pushed with the hand down: holding and pushing lie apart in the hand's own state, so a cloned policy does not
    average them into a nudge."""

    from sim.experts import HOLD_CLEAR_M, HOLD_LIFT_M, PUSH_HEIGHT_M

    scenario = scenario_for_task("push_plate", render=False)
    expert = PushPlateExpert(scenario.task, scenario.object_nominal_W)
    goal = expert.goal

    def step(plate_off_m: float, hand_height_m: float) -> tuple[np.ndarray, float]:
        plate = goal + np.array([plate_off_m, 0.0])
        hand = np.array([plate[0] - expert.contact, plate[1], hand_height_m])  # touching the rim, behind the plate
        obs = plate_observation(hand, plate)
        expert.reset()
        target = hand + expert.select_action(obs)[:3]
        return target, float(np.linalg.norm(target[:2] - plate))

    held, held_r = step(0.0, PUSH_HEIGHT_M)
    assert held[2] == pytest.approx(PUSH_HEIGHT_M + HOLD_LIFT_M)
    assert held_r == pytest.approx(expert.contact + HOLD_CLEAR_M)  # up first, off the rim
    lifted, lifted_r = step(0.0, PUSH_HEIGHT_M + HOLD_LIFT_M)  # already up: stays up, moving in over the plate
    assert lifted[2] == pytest.approx(PUSH_HEIGHT_M + HOLD_LIFT_M) and lifted_r < expert.contact - 0.005
    pushed, pushed_r = step(-0.02, PUSH_HEIGHT_M)  # the plate short of the goal, the hand behind it
    assert pushed[2] == pytest.approx(PUSH_HEIGHT_M)
    assert pushed_r < expert.contact, "the hand does not press into the rim"


def test_the_plate_expert_comes_to_rest_lifted_over_the_plate_not_at_its_rim() -> None:
    """Run as a policy is evaluated, without pushes: the hand ends lifted over the plate, clear of it, with the plate
    within the success radius. A hand that rests low against the rim is what a cloned policy reproduces, and from
    there a blurred action pushes the plate off the goal or drags it round."""
    from sim.experts import HOLD_LIFT_M, PUSH_HEIGHT_M

    base = scenario_for_task("push_plate", render=False)
    task = base.task.model_copy(
        update={"disturbances": base.task.disturbances.model_copy(update={"enabled": False}), "time_limit_s": 12.0}
    )
    scenario = base.model_copy(update={"task": task})
    expert = PushPlateExpert(scenario.task, scenario.object_nominal_W)
    recorder = Recorder(expert)
    config = configurations(scenario.task, "train", seed=0, count=1)[0]
    result = run_episode(StationSim(scenario), config, recorder, seed=0, stop_when_done=False)
    assert result.outcome.success and result.termination == "time_limit"
    for obs, _ in recorder.seen[-10:]:
        hand = obs.X_WE.translation()
        plate = obs.object_pose().translation()
        assert hand[2] > PUSH_HEIGHT_M + 0.9 * HOLD_LIFT_M, "the hand rests low"
        assert np.linalg.norm(hand[:2] - plate[:2]) < expert.radius - 0.02, "the hand rests at the rim"


def test_the_plate_expert_goes_round_the_plate_lifted_over_its_rim() -> None:
    """Off the push line the hand is lifted over the rim (a radius a centimetre short passes over the plate
    instead of dragging it), and it comes down before it reaches the line, still outside the rim."""

    from sim.experts import ORBIT_LIFT_M, ORBIT_RADIUS_M, PUSH_HEIGHT_M

    scenario = scenario_for_task("push_plate", render=False)
    expert = PushPlateExpert(scenario.task, scenario.object_nominal_W)
    plate = expert.goal + np.array([-0.08, 0.0])  # 8 cm short of the goal: the push line is +x

    def target(bearing_deg: float, height_m: float) -> np.ndarray:
        angle = np.pi + np.deg2rad(bearing_deg)  # bearing 0: right behind the plate
        hand = np.array([*(plate + ORBIT_RADIUS_M * np.array([np.cos(angle), np.sin(angle)])), height_m])
        obs = plate_observation(hand, plate)
        expert.reset()
        return hand + expert.select_action(obs)[:3]

    beside = target(90.0, PUSH_HEIGHT_M)  # low beside the plate: up
    assert beside[2] == pytest.approx(PUSH_HEIGHT_M + ORBIT_LIFT_M)
    going_round = target(60.0, PUSH_HEIGHT_M + ORBIT_LIFT_M)  # lifted beside it: stays up, going round
    assert going_round[2] == pytest.approx(PUSH_HEIGHT_M + ORBIT_LIFT_M)
    assert np.linalg.norm(going_round[:2] - plate) > expert.contact
    behind = target(10.0, PUSH_HEIGHT_M + ORBIT_LIFT_M)  # nearly behind it: down, outside the rim
    assert behind[2] == pytest.approx(PUSH_HEIGHT_M)
    assert np.linalg.norm(behind[:2] - plate) > expert.contact
