"""Evaluations on the real robot, run by `vmc eval --robot lcm` in the operator's own process (not queued: someone
must be at the robot): the evaluation row, one rollout row per labelled episode, and where each is recorded.

The rows are the simulated evaluations' (`policy_evaluations` makes them): the evaluation's config says
`robot: lcm`; a rollout's final errors are None (nobody measures them) and its success is the operator's label.
Each episode's rollout row and the evaluation's counts are written in one transaction, so a crash loses nothing
that was complete.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import select

from ml.device import DESCRIPTION as DEVICE_DESCRIPTION
from ml.device import DeviceSpec
from server.db.engine import Database
from server.db.models import Evaluation, Rollout
from server.errors import InvalidInputError
from server.schemas.common import MAX_ID, DbId
from server.services import policy_evaluations as evals
from server.services import store_paths
from server.services import tasks as task_service

if TYPE_CHECKING:
    from ml.evaluation.robot_rollouts import RobotEpisode
    from sim.task_runtime import ObjectConfig

TERMINATION_CHARS = 64  # the rollouts table's column


class RobotEvaluateConfig(BaseModel):
    """Which policy, how many episodes, where the operator is asked to put the object."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    robot: Literal["lcm"] = "lcm"
    policy_job_id: DbId | None = Field(default=None, description="train_policy job whose policy to evaluate.")
    policy_artifact_id: DbId | None = Field(default=None, description="Or the policy artifact itself.")
    task: str | None = Field(default=None, max_length=100, description="Default: the task the policy learned.")
    episodes: int = Field(default=10, ge=1, le=1000, description="Episodes (the operator may stop sooner).")
    seed: int = Field(
        default=1000,
        ge=0,
        le=MAX_ID - 10_000,
        description="Episode i's suggested start is the task's test configuration i from this seed (as in the "
        "simulated evaluation).",
    )
    record: bool = Field(default=True, description="Record each episode for replay.")
    precision: Literal["float32", "bfloat16", "int8"] = Field(
        default="float32", description="How a frozen descriptor network runs in the loop."
    )
    method: str | None = Field(default=None, max_length=100, description="Label in tables (default: the policy's).")
    device: DeviceSpec | None = Field(default=None, description=DEVICE_DESCRIPTION)


@dataclass
class RobotPolicy:
    """The policy a robot evaluation runs, as its artifact says."""

    artifact_id: int
    path: Path
    meta: dict[str, Any]
    task: str
    method: str


def resolve_policy(db: Database, data_dir: Path, config: RobotEvaluateConfig) -> RobotPolicy:
    """The policy file and its task (the config's, else the one it learned); the task must exist."""
    with db.read() as s:
        artifact_id, path, meta = evals.policy_artifact(s, data_dir, config.policy_artifact_id, config.policy_job_id)
        task = config.task or str(dict(meta.get("config", {})).get("task", ""))
        try:
            task_service.get_by_name(s, task)
        except Exception:
            raise InvalidInputError("config.task", f"no task named {task!r}") from None
    return RobotPolicy(artifact_id, path, meta, task, evals.method_name(meta, config.method, config.precision))


def suggested_starts(task: str, seed: int, episodes: int) -> list[tuple[int, ObjectConfig, int]]:
    """(index, configuration, seed) of each episode: the task's test configurations, as the simulated
    evaluation draws them."""
    from sim.scenario import scenario_for_task
    from sim.task_runtime import configurations

    configs = configurations(scenario_for_task(task, render=False).task, "test", seed, episodes)
    return [(i, c, seed + i) for i, c in enumerate(configs)]


def create(db: Database, policy: RobotPolicy, config: RobotEvaluateConfig) -> int:
    """The evaluation row (no job runs it); returns its id."""
    resolved = config.model_copy(update={"task": policy.task, "policy_artifact_id": policy.artifact_id})
    return evals.create_evaluation(db, None, policy.task, policy.method, policy.artifact_id, resolved, policy.meta)


def record_path(data_dir: Path, task: str, evaluation_id: int, index: int) -> Path:
    """Where episode `index` of an evaluation is recorded (the simulated rollouts' place)."""
    return data_dir.resolve() / store_paths.rollout_episode(task, evaluation_id, index)


def store_episode(db: Database, evaluation_id: int, episode: RobotEpisode) -> int:
    """The episode's rollout row (and its recording's episode row), and the evaluation's counts brought up to date,
    in one transaction; returns the rollout id."""
    with db.write() as s:
        evaluation = s.get(Evaluation, evaluation_id)
        if evaluation is None:
            raise InvalidInputError("evaluation_id", f"no evaluation with id {evaluation_id}")
        task = task_service.get(s, evaluation.task_id).name
        rollout = evals.add_rollout(
            s,
            evaluation_id,
            task,
            evaluation.task_id,
            index=episode.index,
            config=episode.config,
            seed=episode.seed,
            success=episode.success,
            termination=episode.termination[:TERMINATION_CHARS],
            steps=episode.steps,
            duration_s=episode.time_s,
            recorded=episode.path is not None,
        )
        labels = list(s.scalars(select(Rollout.success).where(Rollout.evaluation_id == evaluation_id)))
        evaluation.rollout_count = len(labels)
        evaluation.success_count = sum(labels)
        evaluation.success_rate = sum(labels) / len(labels)
        return rollout.id


def finish(db: Database, evaluation_id: int, status: Literal["done", "stopped"]) -> dict[str, Any]:
    """Mark the evaluation `done` (every episode ran) or `stopped` (the operator ended it sooner); returns its
    summary: counts, success rate and its 95 % Wilson interval."""
    from ml.evaluation.intervals import wilson_interval

    with db.write() as s:
        evaluation = s.get(Evaluation, evaluation_id)
        if evaluation is None:
            raise InvalidInputError("evaluation_id", f"no evaluation with id {evaluation_id}")
        low, high = wilson_interval(evaluation.success_count, evaluation.rollout_count)
        evaluation.config = {**dict(evaluation.config), "status": status, "ci95": [low, high]}
        return {
            "evaluation_id": evaluation_id,
            "rollouts": evaluation.rollout_count,
            "successes": evaluation.success_count,
            "success_rate": evaluation.success_rate,
            "status": status,
            "ci95": [low, high],
        }
