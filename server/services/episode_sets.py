"""Resolve a job's episode selection (task, split, ids) to the store paths of usable episodes."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Episode, EpisodeSplit, EpisodeStatus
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
) -> list[tuple[int, Path]]:
    """(id, store path) of the complete or recovered episodes of `task` and `split`, oldest first."""
    with db.read() as s:
        try:
            task_id = task_service.get_by_name(s, task).id
        except Exception:
            raise InvalidInputError("config.task", f"no task named {task!r}") from None
        query = select(Episode.id, Episode.store_path).where(
            Episode.task_id == task_id, Episode.split == EpisodeSplit(split), Episode.status.in_(USABLE)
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
