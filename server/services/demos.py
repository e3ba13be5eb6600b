"""Generate expert demonstrations: episode i comes from seed + i, is written to the store, and gets a row.

Shared by the `generate_demos` job kind and `vmc demos generate`. Re-running with the same `prefix` (a restarted
job) skips episodes already complete and re-records any that were cut short, so nothing is duplicated or lost.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import Field
from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Episode, EpisodeSource, EpisodeSplit, EpisodeStatus
from server.errors import InvalidInputError
from server.queue.kinds import JobResult
from server.schemas.job_configs import GenerateDemosConfig
from server.services import episodes, store_paths
from server.services import tasks as task_service


@dataclass(frozen=True)
class DemoProgress:
    """Reported after each episode."""

    done: int
    total: int
    success: bool
    episode_id: int


def _scenario(config: GenerateDemosConfig, task_config: dict[str, Any]) -> Any:
    from sim.scenario import Scenario
    from sim.tasks import TaskConfig

    task = TaskConfig.model_validate(task_config)
    if config.disturbances is not None:
        task = task.model_copy(
            update={"disturbances": task.disturbances.model_copy(update={"enabled": config.disturbances})}
        )
    scenario = Scenario(task=task, render=config.render, seed=config.seed)
    if config.resolution is not None:
        scenario = scenario.with_resolution(*config.resolution)
    return scenario


def task_row(db: Database, name: str) -> tuple[int, dict[str, Any]]:
    """The id and config of the task named `name` (422 naming `config.task` when there is none)."""
    with db.read() as s:
        try:
            task_row = task_service.get_by_name(s, name)
        except Exception:
            raise InvalidInputError("config.task", f"no task named {name!r}") from None
        return task_row.id, dict(task_row.config)


def task_scenario(db: Database, config: GenerateDemosConfig) -> Any:
    """The scenario demonstrations of `config` are recorded in (the task row's config, its overrides)."""
    return _scenario(config, task_row(db, config.task)[1])


class DemosResult(JobResult):
    """The episodes recorded (or found complete) for one run of `generate_demos`."""

    task: str
    episodes: int = Field(description="How many episodes there are now, recorded by this run or an earlier one.")
    episode_ids: list[int]
    recorded_successes: int = Field(description="How many of the episodes this run recorded ended in success.")


def generate_demos(
    db: Database,
    data_dir: Path,
    config: GenerateDemosConfig,
    prefix: str,
    on_episode: Callable[[DemoProgress], None] = lambda _p: None,
    should_stop: Callable[[], bool] = lambda: False,
) -> DemosResult:
    """Record `config.episodes` expert episodes under `episodes/<task>/<prefix>/`; returns a summary."""
    from sim.simulation import StationSim

    store_paths.group_name(prefix)  # refused before anything is written
    task_id, task_config = task_row(db, config.task)
    scenario = _scenario(config, task_config)
    sim = StationSim(scenario, parallel_render=config.parallel_render)
    try:
        return _record_all(db, data_dir, config, prefix, sim, task_id, on_episode, should_stop)
    finally:
        sim.close()


def _record_all(
    db: Database,
    data_dir: Path,
    config: GenerateDemosConfig,
    prefix: str,
    sim: Any,
    task_id: int,
    on_episode: Callable[[DemoProgress], None],
    should_stop: Callable[[], bool],
) -> DemosResult:
    from sim.commands import ExecutionNoise
    from sim.episode_writer import remove_leftovers
    from sim.episodes import run_episode
    from sim.experts import expert_for
    from sim.task_runtime import configurations

    scenario = sim.scenario
    expert = expert_for(scenario.task, scenario.object_nominal_W)
    configs = configurations(scenario.task, config.split, config.seed, config.episodes)
    data_dir = data_dir.resolve()
    successes, ids = 0, []
    for i, object_config in enumerate(configs):
        if should_stop():
            break
        rel = store_paths.expert_episode(config.task, prefix, i)
        episode_id, done = _episode_row(db, task_id, rel, config, i, object_config)
        if done:
            ids.append(episode_id)
            continue
        final = data_dir / rel
        remove_leftovers(final)  # a re-recorded episode is reproducible from its seed
        final.parent.mkdir(parents=True, exist_ok=True)
        result = run_episode(
            sim,
            object_config,
            expert,
            seed=config.seed + i,
            record_to=final,
            attrs={"episode_id": episode_id, "split": config.split, "source": "expert"},
            hold_after_done_s=config.hold_after_done_s,
            stop_when_done=not config.to_time_limit,
            execution_noise=ExecutionNoise(config.execution_noise_m, config.execution_noise_deg),
        )
        with db.write() as s:
            episode = s.get(Episode, episode_id)
            assert episode is not None
            episode.status = EpisodeStatus.complete
            episode.success = result.outcome.success
            episode.frame_count = result.steps
            episode.duration_s = result.sim_time_s
        successes += result.outcome.success
        ids.append(episode_id)
        on_episode(DemoProgress(i + 1, config.episodes, result.outcome.success, episode_id))
    return DemosResult(task=config.task, episodes=len(ids), episode_ids=ids, recorded_successes=successes)


def _episode_row(
    db: Database, task_id: int, rel: str, config: GenerateDemosConfig, index: int, object_config: Any
) -> tuple[int, bool]:
    """The row for episode `index` (created if missing) and whether it is already complete."""
    with db.write() as s:
        episode = s.scalars(select(Episode).where(Episode.store_path == rel)).first()
        if episode is None:
            episode = episodes.add_row(
                s,
                task_id=task_id,
                source=EpisodeSource.expert,
                split=EpisodeSplit(config.split),
                store_path=rel,
                seed=config.seed + index,
                **episodes.placement(object_config),
            )
        return episode.id, episode.status is EpisodeStatus.complete


def check_expert(db: Database, task: str, rollouts: int, seed: int, disturbances: bool | None) -> dict[str, Any]:
    """The expert on test configurations i = 0..rollouts-1 (from seed + i), run as a policy is evaluated: its
    success with a 95 % interval, each failure's errors, and how sharply its setpoint answers the states it visits
    (`sim.expert_gains`: what a cloned policy has to reproduce)."""
    from dataclasses import asdict

    from ml.evaluation.intervals import wilson_interval
    from sim.expert_check import expert_as_policy
    from sim.expert_gains import Visit, setpoint_gains

    config = GenerateDemosConfig(task=task, episodes=rollouts, disturbances=disturbances, render=False)
    scenario = task_scenario(db, config)
    visits: list[Visit] = []
    results = expert_as_policy(scenario, seed, rollouts, visits)
    successes = sum(r.success for r in results)
    return {
        "task": task,
        "method": "expert",
        "rollouts": len(results),
        "successes": successes,
        "success_rate": successes / len(results),
        "ci95": list(wilson_interval(successes, len(results))),
        "seed": seed,
        "disturbances": scenario.task.disturbances.enabled,
        "pushes": sum(r.pushes for r in results),
        "failed": [
            {"index": r.index, "translation_error_m": r.translation_error_m, "rotation_error_deg": r.rotation_error_deg}
            for r in results
            if not r.success
        ],
        "setpoint_gain": asdict(setpoint_gains(visits, scenario.controller, seed)),
    }
