"""Evaluations and their per-rollout rows."""

from __future__ import annotations

import shutil
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.models import Artifact, Episode, Evaluation, Job, Rollout, Task
from server.errors import InvalidInputError, NotFoundError
from server.schemas.evaluations import EvaluationCreate
from server.services import episodes as episode_service
from server.services.paging import page


def get(session: Session, evaluation_id: int) -> Evaluation:
    evaluation = session.get(Evaluation, evaluation_id)
    if evaluation is None:
        raise NotFoundError("evaluation", evaluation_id)
    return evaluation


def list_evaluations(
    session: Session, offset: int, limit: int, *, task_id: int | None = None, method: str | None = None
) -> tuple[list[Evaluation], int]:
    query = select(Evaluation)
    if task_id is not None:
        query = query.where(Evaluation.task_id == task_id)
    if method is not None:
        query = query.where(Evaluation.method == method)
    return page(session, query, offset, limit, Evaluation.id.desc())


def create(session: Session, body: EvaluationCreate) -> Evaluation:
    """Store an evaluation with its rollouts; the success rate is computed from them."""
    if session.get(Task, body.task_id) is None:
        raise InvalidInputError("task_id", f"no task with id {body.task_id}")
    if body.job_id is not None and session.get(Job, body.job_id) is None:
        raise InvalidInputError("job_id", f"no job with id {body.job_id}")
    if body.policy_artifact_id is not None and session.get(Artifact, body.policy_artifact_id) is None:
        raise InvalidInputError("policy_artifact_id", f"no artifact with id {body.policy_artifact_id}")
    for i, r in enumerate(body.rollouts):
        if r.episode_id is not None and session.get(Episode, r.episode_id) is None:
            raise InvalidInputError(f"rollouts.{i}.episode_id", f"no episode with id {r.episode_id}")
    successes = sum(r.success for r in body.rollouts)
    evaluation = Evaluation(
        **body.model_dump(exclude={"rollouts"}),
        rollout_count=len(body.rollouts),
        success_count=successes,
        success_rate=successes / len(body.rollouts) if body.rollouts else None,
    )
    session.add(evaluation)
    session.flush()
    session.add_all(Rollout(evaluation_id=evaluation.id, **r.model_dump()) for r in body.rollouts)
    session.flush()
    return evaluation


def rollouts(session: Session, evaluation_id: int, offset: int, limit: int) -> tuple[list[Rollout], int]:
    get(session, evaluation_id)
    query = select(Rollout).where(Rollout.evaluation_id == evaluation_id)
    return page(session, query, offset, limit, Rollout.index, Rollout.id)


def record_folder(data_dir: Path, task: str, evaluation_id: int) -> Path:
    """Where the rollouts of an evaluation of task `task` (its name) are recorded."""
    return data_dir / "episodes" / task / "rollouts" / f"evaluation_{evaluation_id}"


def delete(session: Session, evaluation_id: int, data_dir: Path) -> None:
    """Delete the evaluation, its rollouts and the episodes they recorded (rows and folders): a later evaluation
    given the same id (SQLite reuses the highest one) must not find them in its folder."""
    evaluation = get(session, evaluation_id)
    task = session.get(Task, evaluation.task_id)
    recorded = session.scalars(
        select(Episode.id).join(Rollout, Rollout.episode_id == Episode.id).where(Rollout.evaluation_id == evaluation_id)
    ).all()
    session.delete(evaluation)
    session.flush()
    for episode_id in recorded:
        episode_service.delete(session, episode_id, data_dir)
    if task is not None:  # what is left there: partial recordings of a shard that was killed
        shutil.rmtree(record_folder(data_dir, task.name, evaluation_id), ignore_errors=True)
