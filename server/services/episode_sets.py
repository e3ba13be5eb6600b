"""Resolve a job's episode selection (task, split, ids) to the store paths of usable episodes."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Episode, EpisodeSource, EpisodeSplit, EpisodeStatus, Job, JobStatus
from server.errors import InvalidInputError
from server.services import tasks as task_service

USABLE = (EpisodeStatus.complete, EpisodeStatus.recovered)


def select_episodes(
    db: Database,
    data_dir: Path,
    task: str,
    split: str,
    episode_ids: list[int] | None = None,
    max_episodes: int | None = None,
    sources: tuple[EpisodeSource, ...] = (EpisodeSource.teleop, EpisodeSource.expert),
) -> list[tuple[int, Path]]:
    """(id, store path) of the complete or recovered demonstrations of `task` and `split`, oldest first.

    Policy rollouts are episodes too (source `policy`); they are left out unless `sources` names them.
    """
    with db.read() as s:
        try:
            task_id = task_service.get_by_name(s, task).id
        except Exception:
            raise InvalidInputError("config.task", f"no task named {task!r}") from None
        query = select(Episode.id, Episode.store_path).where(
            Episode.task_id == task_id,
            Episode.split == EpisodeSplit(split),
            Episode.status.in_(USABLE),
            Episode.source.in_(sources),
        )
        if episode_ids is not None:
            query = query.where(Episode.id.in_(episode_ids))
        rows = list(s.execute(query.order_by(Episode.id)).all())
    if episode_ids is not None:
        missing = sorted(set(episode_ids) - {r[0] for r in rows})
        if missing:
            raise InvalidInputError("config.episode_ids", f"not usable episodes of {task!r}/{split}: {missing}")
    if max_episodes is not None:
        rows = rows[:max_episodes]
    return [(int(i), data_dir.resolve() / p) for i, p in rows]


def demo_episode_ids(db: Database, demos_job_id: int | None, episode_ids: list[int] | None) -> list[int] | None:
    """`episode_ids`, or the episodes that the generate_demos job `demos_job_id` recorded (the two are exclusive)."""
    if demos_job_id is None:
        return episode_ids
    if episode_ids is not None:
        raise InvalidInputError("config.demos_job_id", "give episode_ids or demos_job_id, not both")
    with db.read() as s:
        job = s.get(Job, demos_job_id)
        if job is None or job.kind != "generate_demos":
            raise InvalidInputError("config.demos_job_id", f"no generate_demos job with id {demos_job_id}")
        if job.status is not JobStatus.succeeded or not job.result:
            raise InvalidInputError("config.demos_job_id", f"generate_demos job {demos_job_id} is {job.status.value}")
        from server.services.demos import DemosResult  # the demos service records episodes, this one reads them

        return DemosResult.model_validate(job.result).episode_ids
