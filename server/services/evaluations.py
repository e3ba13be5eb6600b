"""Evaluations and their per-rollout rows."""

from __future__ import annotations

import shutil
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.models import Artifact, Episode, EpisodeSource, Evaluation, Job, Rollout, Task
from server.errors import InvalidInputError, NotFoundError
from server.schemas.evaluations import EvaluationCreate
from server.services import episodes as episode_service
from server.services import store_paths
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
        if r.episode_id is None:
            continue
        episode = session.get(Episode, r.episode_id)
        if episode is None:
            raise InvalidInputError(f"rollouts.{i}.episode_id", f"no episode with id {r.episode_id}")
        if episode.source is not EpisodeSource.policy:
            raise InvalidInputError(
                f"rollouts.{i}.episode_id", f"episode {r.episode_id} is a {episode.source} episode, not a rollout"
            )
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


def owned_episodes(session: Session, evaluation: Evaluation) -> list[int]:
    """The rollout episodes the evaluation's shards recorded: linked from its rollouts and stored in its own
    rollout folder. Another row's episode that a rollout merely names is not among them."""
    task = session.get(Task, evaluation.task_id)
    if task is None:
        return []
    folder = store_paths.rollout_folder(task.name, evaluation.id)
    rows = session.execute(
        select(Episode.id, Episode.store_path)
        .join(Rollout, Rollout.episode_id == Episode.id)
        .where(Rollout.evaluation_id == evaluation.id, Episode.source == EpisodeSource.policy)
    ).all()
    return [episode_id for episode_id, path in rows if store_paths.inside(path, folder)]


def delete(session: Session, evaluation_id: int, data_dir: Path) -> None:
    """Delete the evaluation, its rollouts and the episodes its shards recorded (rows and folders): a later
    evaluation given the same id (SQLite reuses the highest one) must not find them in its folder."""
    evaluation = get(session, evaluation_id)
    task = session.get(Task, evaluation.task_id)
    recorded = owned_episodes(session, evaluation)
    session.delete(evaluation)
    session.flush()
    for episode_id in recorded:
        episode_service.delete(session, episode_id, data_dir)
    if task is None:
        return
    # What is left in its folder: partial recordings of a shard that was killed (unless a row still lives there).
    rel = store_paths.rollout_folder(task.name, evaluation_id)
    folder = store_paths.owned_folder(data_dir, rel)
    others = select(Episode.id).where(Episode.store_path.startswith(rel + "/", autoescape=True))
    if folder is not None and session.scalars(others).first() is None:
        shutil.rmtree(folder, ignore_errors=True)
