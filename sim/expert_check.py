"""The scripted expert run the way a policy is evaluated: on the test configurations, never stopped when done,
pushed through the whole disturbance window. A policy cannot be judged against an expert that fails there."""

from __future__ import annotations

from dataclasses import dataclass

from sim.episodes import run_episode
from sim.expert_gains import Visit, VisitRecorder
from sim.experts import Controller, expert_for
from sim.scenario import Scenario
from sim.simulation import StationSim
from sim.task_runtime import ObjectConfig, configurations


@dataclass(frozen=True)
class ExpertRollout:
    """One test configuration's outcome."""

    index: int
    config: ObjectConfig
    success: bool
    translation_error_m: float
    rotation_error_deg: float
    pushes: int


def expert_as_policy(
    scenario: Scenario, seed: int, count: int, visits: list[Visit] | None = None, every: int = 5
) -> list[ExpertRollout]:
    """Test configuration i (and its pushes) from seed + i, as `evaluate` draws them; rendering off. With `visits`,
    every `every`-th state the expert acts on is appended to it (`sim.expert_gains`)."""
    scenario = scenario.model_copy(update={"render": False})
    sim = StationSim(scenario)
    expert: Controller = expert_for(scenario.task, scenario.object_nominal_W)
    if visits is not None:
        expert = VisitRecorder(expert, every, visits)
    results = []
    try:
        for i, config in enumerate(configurations(scenario.task, "test", seed, count)):
            result = run_episode(sim, config, expert, seed=seed + i, stop_when_done=False)
            outcome = result.outcome
            results.append(
                ExpertRollout(
                    i,
                    config,
                    outcome.success,
                    outcome.translation_error_m,
                    outcome.rotation_error_deg,
                    len(result.pushes),
                )
            )
    finally:
        sim.close()
    return results
