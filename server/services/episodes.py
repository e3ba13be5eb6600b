"""Episodes: rows describing recorded demonstrations; their arrays live in the episode store."""

from __future__ import annotations

import shutil
import uuid
from pathlib import Path, PurePosixPath

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.models import Episode, EpisodeSource, EpisodeSplit, EpisodeStatus, Task
from server.errors import ConflictError, InvalidInputError, NotFoundError
from server.schemas.episodes import EpisodeCreate, EpisodeUpdate
from server.services.paging import page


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


def safe_store_path(raw: str) -> str:
    """A store path relative to the data folder; absolute paths and `..` are refused."""
    path = PurePosixPath(raw.replace("\\", "/"))
    if path.is_absolute() or ".." in path.parts or not path.parts or any(p in ("", ".") for p in path.parts):
        raise InvalidInputError("store_path", "must be a relative path inside the data folder, without '..'")
    if "\x00" in raw:
        raise InvalidInputError("store_path", "must not contain NUL")
    return str(path)


def create(session: Session, body: EpisodeCreate) -> Episode:
    task = session.get(Task, body.task_id)
    if task is None:
        raise InvalidInputError("task_id", f"no task with id {body.task_id}")
    store_path = safe_store_path(body.store_path) if body.store_path else None
    if store_path is None:
        store_path = f"episodes/{task.name}/ep_{uuid.uuid4().hex[:12]}.zarr"
    if session.scalars(select(Episode.id).where(Episode.store_path == store_path)).first() is not None:
        raise ConflictError(f"an episode already uses store path {store_path!r}")
    episode = Episode(**body.model_dump(exclude={"store_path"}), store_path=store_path)
    session.add(episode)
    session.flush()
    return episode


def update(session: Session, episode_id: int, body: EpisodeUpdate) -> Episode:
    episode = get(session, episode_id)
    for field, value in body.model_dump(exclude_unset=True).items():
        if value is None and field != "success":
            raise InvalidInputError(field, "may not be null")
        setattr(episode, field, value)
    session.flush()
    return episode


def delete(session: Session, episode_id: int, data_dir: Path) -> None:
    """Delete the row and its store folder (the user asked for it explicitly)."""
    episode = get(session, episode_id)
    store = (data_dir / episode.store_path).resolve()
    session.delete(episode)
    session.flush()
    if store.is_relative_to(data_dir.resolve()) and store.exists():
        shutil.rmtree(store, ignore_errors=True)
