"""The expert run as a policy is evaluated: the test configurations `vmc eval` draws, never stopped when done."""

from __future__ import annotations

from sim.expert_check import expert_as_policy
from sim.scenario import scenario_for_task
from sim.task_runtime import configurations


def test_the_expert_runs_on_the_evaluation_s_test_configurations_to_the_time_limit() -> None:
    scenario = scenario_for_task("reach_t", render=False)
    task = scenario.task.model_copy(update={"time_limit_s": 3.0})
    rollouts = expert_as_policy(scenario.model_copy(update={"task": task}), seed=1000, count=2)
    assert [r.config for r in rollouts] == configurations(task, "test", 1000, 2)
    assert all(r.success for r in rollouts), rollouts
    assert all(r.translation_error_m < 0.01 for r in rollouts)
