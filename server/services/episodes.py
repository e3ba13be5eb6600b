"""Episodes: rows describing recorded demonstrations; their arrays live in the episode store."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import TypedDict

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.models import Episode, EpisodeSource, EpisodeSplit, EpisodeStatus, Task
from server.errors import InvalidInputError, NotFoundError
from server.schemas.episodes import EpisodeCreate, EpisodeUpdate
from server.services import store_paths
from server.services.paging import page
from sim.task_runtime import ObjectConfig

log = logging.getLogger("vmc.episodes")


def get(session: Session, episode_id: int) -> Episode:
    episode = session.get(Episode, episode_id)
    if episode is None:
        raise NotFoundError("episode", episode_id)
    return episode


def list_episodes(
    session: Session,
    offset: int,
    limit: int,
    *,
    task_id: int | None = None,
    status: EpisodeStatus | None = None,
    source: EpisodeSource | None = None,
    split: EpisodeSplit | None = None,
    success: bool | None = None,
) -> tuple[list[Episode], int]:
    query = select(Episode)
    for column, value in (
        (Episode.task_id, task_id),
        (Episode.status, status),
        (Episode.source, source),
        (Episode.split, split),
        (Episode.success, success),
    ):
        if value is not None:
            query = query.where(column == value)
    return page(session, query, offset, limit, Episode.id)


class Placement(TypedDict):
    """An object configuration as the row's columns."""

    object_x: float
    object_y: float
    object_yaw_deg: float


def placement(config: ObjectConfig) -> Placement:
    """An object configuration as the row's columns."""
    return Placement(object_x=config.x, object_y=config.y, object_yaw_deg=config.yaw_deg)


def add_row(
    session: Session,
    *,
    task_id: int,
    source: EpisodeSource,
    split: EpisodeSplit,
    store_path: str,
    status: EpisodeStatus = EpisodeStatus.recording,
    seed: int | None = None,
    success: bool | None = None,
    frame_count: int = 0,
    duration_s: float = 0.0,
    object_x: float | None = None,
    object_y: float | None = None,
    object_yaw_deg: float | None = None,
) -> Episode:
    """The one place episode rows are made, for every source (expert, teleop, rollout, the API).

    `store_path` is one that `store_paths` derived for that source: no row names a path a client chose.
    """
    episode = Episode(
        task_id=task_id,
        source=source,
        split=split,
        status=status,
        store_path=store_path,
        seed=seed,
        success=success,
        frame_count=frame_count,
        duration_s=duration_s,
        object_x=object_x,
        object_y=object_y,
        object_yaw_deg=object_yaw_deg,
    )
    session.add(episode)
    session.flush()
    return episode


def create(session: Session, body: EpisodeCreate) -> Episode:
    """A new episode row; the server chooses its store path (`store_paths.api_episode`)."""
    task = session.get(Task, body.task_id)
    if task is None:
        raise InvalidInputError("task_id", f"no task with id {body.task_id}")
    return add_row(session, **body.model_dump(), store_path=store_paths.api_episode(task.name))


def update(session: Session, episode_id: int, body: EpisodeUpdate) -> Episode:
    episode = get(session, episode_id)
    for field, value in body.model_dump(exclude_unset=True).items():
        if value is None and field != "success":
            raise InvalidInputError(field, "may not be null")
        setattr(episode, field, value)
    session.flush()
    return episode


def delete(session: Session, episode_id: int, data_dir: Path) -> None:
    """Delete the row and the one zarr group it owns (the user asked for it explicitly). A row whose store path
    the server did not derive (`store_paths.owned_store` is None) loses its row only: its files are left alone."""
    episode = get(session, episode_id)
    store_path = episode.store_path
    session.delete(episode)
    session.flush()
    folder = store_paths.owned_store(data_dir, store_path)
    if folder is None:
        log.warning(
            "episode %d: store path %r is not one the server derives; its files are left", episode_id, store_path
        )
        return
    # Defence in depth: a folder that holds another row's store is never removed.
    if (
        session.scalars(
            select(Episode.id).where(Episode.store_path.startswith(store_path + "/", autoescape=True))
        ).first()
        is not None
    ):
        log.warning("episode %d: %r holds other episodes; its files are left", episode_id, store_path)
        return
    if folder.is_dir():
        shutil.rmtree(folder, ignore_errors=True)
