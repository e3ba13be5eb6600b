"""Episode routes."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from server.api.deps import DbDep, Id, PageDep, SettingsDep
from server.db.models import EpisodeSource, EpisodeSplit, EpisodeStatus
from server.schemas.common import Page
from server.schemas.episodes import EpisodeCreate, EpisodePublic, EpisodeUpdate
from server.services import episodes

router = APIRouter(prefix="/episodes", tags=["episodes"])


@router.get("")
def list_episodes(
    db: DbDep,
    paging: PageDep,
    task_id: Id | None = None,
    status: EpisodeStatus | None = None,
    source: EpisodeSource | None = None,
    split: EpisodeSplit | None = None,
    success: bool | None = None,
) -> Page[EpisodePublic]:
    with db.read() as s:
        rows, count = episodes.list_episodes(
            s,
            paging.offset,
            paging.limit,
            task_id=task_id,
            status=status,
            source=source,
            split=split,
            success=success,
        )
        return Page(data=[EpisodePublic.model_validate(e) for e in rows], count=count)


@router.post("", status_code=status.HTTP_201_CREATED)
def create_episode(db: DbDep, body: EpisodeCreate) -> EpisodePublic:
    with db.write() as s:
        return EpisodePublic.model_validate(episodes.create(s, body))


@router.get("/{episode_id}")
def get_episode(db: DbDep, episode_id: Id) -> EpisodePublic:
    with db.read() as s:
        return EpisodePublic.model_validate(episodes.get(s, episode_id))


@router.patch("/{episode_id}")
def update_episode(db: DbDep, episode_id: Id, body: EpisodeUpdate) -> EpisodePublic:
    with db.write() as s:
        return EpisodePublic.model_validate(episodes.update(s, episode_id, body))


@router.delete("/{episode_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_episode(db: DbDep, settings: SettingsDep, episode_id: Id) -> Response:
    with db.write() as s:
        episodes.delete(s, episode_id, settings.data_dir)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
