"""Evaluations run by the job queue: the evaluation row, each shard's work, the rollout rows, the summary."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.engine import Database
from server.db.models import Episode, EpisodeSource, EpisodeSplit, EpisodeStatus, Evaluation, Rollout
from server.errors import InvalidInputError
from server.queue.kinds import JobResult
from server.services import artifacts as artifact_service
from server.services import episodes, store_paths
from server.services import tasks as task_service

if TYPE_CHECKING:
    from ml.evaluation.rollouts import RolloutRecord
    from ml.policies.runtime import Precision
    from server.queue.context import JobContext
    from sim.task_runtime import ObjectConfig
    from sim.tasks import TaskConfig


def policy_artifact(
    session: Session, data_dir: Path, artifact_id: int | None, job_id: int | None
) -> tuple[int, Path, dict[str, Any]]:
    """The policy an evaluation names (its artifact, else the newest of its train_policy job): the artifact's id,
    its file and its meta (the training config, the method, the lineage); errors name the config field."""
    if artifact_id is not None:
        artifact = artifact_service.get(session, artifact_id)
        if artifact.kind != "policy":
            raise InvalidInputError("config.policy_artifact_id", f"artifact {artifact.id} is a {artifact.kind}")
        path = artifact_service.resolve_file(data_dir, artifact.path)
    elif job_id is not None:
        artifact, path = artifact_service.job_artifact(session, data_dir, job_id, "policy", "config.policy_job_id")
    else:
        raise InvalidInputError("config.policy_job_id", "name the policy: policy_job_id or policy_artifact_id")
    return artifact.id, path, dict(artifact.meta)


def method_name(meta: dict[str, Any], method: str | None, precision: str = "float32") -> str:
    """What an evaluation is called in tables: the given name, else the policy's method (and its precision when
    it is not float32)."""
    name = method or str(meta.get("method", "policy"))
    return name if method is not None or precision == "float32" else f"{name}[{precision}]"


def create_evaluation(
    db: Database,
    job_id: int | None,
    task: str,
    method: str,
    policy_artifact_id: int,
    config: BaseModel,
    meta: dict[str, Any],
) -> int:
    """The evaluation row (no rollouts yet); its config holds the evaluation settings and the policy's lineage.
    `job_id`: the evaluate job that runs it (None: run by a command, as on the real robot)."""
    with db.write() as s:
        try:
            task_id = task_service.get_by_name(s, task).id
        except Exception:
            raise InvalidInputError("config.task", f"no task named {task!r}") from None
        evaluation = Evaluation(
            task_id=task_id,
            job_id=job_id,
            method=method,
            policy_artifact_id=policy_artifact_id,
            config={
                **config.model_dump(mode="json"),
                "status": "running",
                "train_episode_ids": list(meta.get("train_episode_ids", [])),
            },
        )
        s.add(evaluation)
        s.flush()
        return evaluation.id


@dataclass
class ShardPlan:
    evaluation_id: int
    task: str
    task_id: int
    policy_path: Path
    todo: list[tuple[int, ObjectConfig, int]]  # (index, configuration, seed)
    done: int
    data_dir: Path | None  # where rollouts are recorded (None: not recorded)
    disturbances: bool | None
    precision: Precision = "float32"
    device: str | None = None  # the evaluation's `device` (None: each shard's worker setting)

    def record_path(self, index: int) -> Path:
        """Where rollout `index` is recorded (only when the evaluation records)."""
        assert self.data_dir is not None
        return self.data_dir / store_paths.rollout_episode(self.task, self.evaluation_id, index)


def shard_plan(db: Database, data_dir: Path, evaluation_id: int, shard: int, shards: int) -> ShardPlan:
    """This shard's test configurations that have no rollout row yet."""
    from sim.scenario import scenario_for_task
    from sim.task_runtime import configurations

    with db.read() as s:
        evaluation = s.get(Evaluation, evaluation_id)
        if evaluation is None:
            raise InvalidInputError("config.evaluation_id", f"no evaluation with id {evaluation_id}")
        cfg = dict(evaluation.config)
        if evaluation.policy_artifact_id is None:
            raise InvalidInputError("config.evaluation_id", f"evaluation {evaluation_id} names no policy")
        artifact = artifact_service.get(s, evaluation.policy_artifact_id)
        policy_path = artifact_service.resolve_file(data_dir, artifact.path)
        done = set(s.scalars(select(Rollout.index).where(Rollout.evaluation_id == evaluation_id)))
        task_id = evaluation.task_id
    task = str(cfg["task"])
    seed, count = int(cfg["seed"]), int(cfg["rollouts"])
    all_configs = configurations(scenario_for_task(task, render=False).task, "test", seed, count)
    mine = [i for i in range(count) if i % shards == shard]
    todo = [(i, all_configs[i], seed + i) for i in mine if i not in done]
    record = bool(cfg["record"])
    return ShardPlan(
        evaluation_id,
        task,
        task_id,
        policy_path,
        todo,
        len(mine) - len(todo),
        data_dir.resolve() if record else None,
        cfg.get("disturbances"),
        cfg.get("precision", "float32"),
        cfg.get("device"),
    )


def store_rollout(db: Database, data_dir: Path, plan: ShardPlan, record: RolloutRecord) -> int:
    """The rollout row (and the episode row of its recording); returns the rollout id."""
    with db.write() as s:
        return add_rollout(
            s,
            plan.evaluation_id,
            plan.task,
            plan.task_id,
            index=record.index,
            config=record.config,
            seed=record.seed,
            success=record.success,
            termination=record.termination,
            steps=record.steps,
            duration_s=record.sim_time_s,
            recorded=record.path is not None,
            translation_error_m=record.translation_error_m,
            rotation_error_deg=record.rotation_error_deg,
        ).id


def add_rollout(
    s: Session,
    evaluation_id: int,
    task: str,
    task_id: int,
    *,
    index: int,
    config: ObjectConfig,
    seed: int,
    success: bool,
    termination: str,
    steps: int,
    duration_s: float,
    recorded: bool,
    translation_error_m: float | None = None,
    rotation_error_deg: float | None = None,
) -> Rollout:
    """Rollout `index` of an evaluation and, when it was `recorded` (at `store_paths.rollout_episode`), the episode
    row of its recording. Final errors are None where nobody measured them (the real robot)."""
    episode_id = None
    if recorded:
        episode_id = episodes.add_row(
            s,
            task_id=task_id,
            source=EpisodeSource.policy,
            split=EpisodeSplit.test,
            store_path=store_paths.rollout_episode(task, evaluation_id, index),
            status=EpisodeStatus.complete,
            seed=seed,
            success=success,
            frame_count=steps,
            duration_s=duration_s,
            **episodes.placement(config),
        ).id
    rollout = Rollout(
        evaluation_id=evaluation_id,
        index=index,
        object_x=config.x,
        object_y=config.y,
        object_yaw_deg=config.yaw_deg,
        success=success,
        translation_error_m=translation_error_m,
        rotation_error_deg=rotation_error_deg,
        termination=termination,
        episode_id=episode_id,
    )
    s.add(rollout)
    s.flush()
    return rollout


def success_map_points(
    session: Session, evaluation: Evaluation, task: TaskConfig
) -> tuple[list[Rollout], list[dict[str, Any]], list[dict[str, Any]]]:
    """An evaluation's rollout rows, their success-map points and the training configurations (the inputs of
    `ml.evaluation.success_map.success_map_data`)."""
    from sim.task_runtime import outcome_score

    rows = list(session.scalars(select(Rollout).where(Rollout.evaluation_id == evaluation.id).order_by(Rollout.index)))
    train_ids = [int(i) for i in evaluation.config.get("train_episode_ids", [])]
    train = list(session.scalars(select(Episode).where(Episode.id.in_(train_ids)))) if train_ids else []
    points = [
        {
            "index": r.index,
            "x": r.object_x,
            "y": r.object_y,
            "yaw_deg": r.object_yaw_deg,
            "success": r.success,
            "score": outcome_score(task, r.translation_error_m or 0.0, r.rotation_error_deg or 0.0),
            "translation_error_m": r.translation_error_m,
            "rotation_error_deg": r.rotation_error_deg,
        }
        for r in rows
    ]
    train_configs = [
        {"x": e.object_x or 0.0, "y": e.object_y or 0.0, "yaw_deg": e.object_yaw_deg or 0.0} for e in train
    ]
    return rows, points, train_configs


class EvaluationSummary(JobResult):
    """An evaluation's outcome over its rollouts, and its success map."""

    evaluation_id: int
    rollouts: int
    successes: int
    success_rate: float | None
    status: str
    ci95: tuple[float, float] = Field(description="95 % Wilson interval of the success rate.")
    success_map_artifact_id: int
    success_map_png_artifact_id: int


def summarize(ctx: JobContext, evaluation_id: int) -> EvaluationSummary:
    """Success count and rate with a 95 % Wilson interval, and the success map (JSON + PNG artifacts)."""
    from ml.evaluation.intervals import wilson_interval
    from ml.evaluation.success_map import success_map_data, success_map_png
    from sim.atomic_io import atomic_write_bytes
    from sim.scenario import scenario_for_task

    with ctx.db.read() as s:
        evaluation = s.get(Evaluation, evaluation_id)
        if evaluation is None:
            raise InvalidInputError("config.evaluation_id", f"no evaluation with id {evaluation_id}")
        cfg = dict(evaluation.config)
        method = evaluation.method
        task = scenario_for_task(str(cfg["task"]), render=False).task
        rows, rollouts, train_configs = success_map_points(s, evaluation, task)
        s.expunge_all()
    successes = sum(r.success for r in rows)
    low, high = wilson_interval(successes, len(rows))
    data = success_map_data(str(cfg["task"]), rollouts, train_configs)
    data.update({"evaluation_id": evaluation_id, "method": method, "ci95": [low, high]})
    for point, row in zip(data["points"], rows, strict=True):
        point["rollout_id"], point["episode_id"] = row.id, row.episode_id
    ctx.job_dir.mkdir(parents=True, exist_ok=True)
    json_path = ctx.job_dir / "success_map.json"
    atomic_write_bytes(json_path, json.dumps(data).encode())
    png_path = success_map_png(data, ctx.job_dir / "success_map.png", title=f"{method} on {cfg['task']}")
    json_id = ctx.add_artifact("success_map", json_path, {"evaluation_id": evaluation_id, "format": "json"})
    png_id = ctx.add_artifact("success_map", png_path, {"evaluation_id": evaluation_id, "format": "png"})
    rate = successes / len(rows) if rows else None
    summary = {
        "status": "done",
        "ci95": [low, high],
        "success_map_artifact_id": json_id,
        "success_map_png_artifact_id": png_id,
    }
    with ctx.db.write() as s:
        evaluation = s.get(Evaluation, evaluation_id)
        assert evaluation is not None
        evaluation.rollout_count = len(rows)
        evaluation.success_count = successes
        evaluation.success_rate = rate
        evaluation.config = {**dict(evaluation.config), **summary}
    return EvaluationSummary(
        evaluation_id=evaluation_id, rollouts=len(rows), successes=successes, success_rate=rate, **summary
    )
