"""Episode routes."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response, status

from server.api.deps import DbDep, Id, PageDep, SettingsDep
from server.api.errors import DECLARED_QUERY_ONLY, ERROR_RESPONSES
from server.db.models import EpisodeSource, EpisodeSplit, EpisodeStatus
from server.schemas.common import Page
from server.schemas.episodes import EpisodeCreate, EpisodePublic, EpisodeReplay, EpisodeUpdate
from server.services import episode_media, episodes

router = APIRouter(prefix="/episodes", tags=["episodes"], responses=ERROR_RESPONSES, dependencies=DECLARED_QUERY_ONLY)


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


@router.get("/{episode_id}/image", response_class=Response, responses={200: {"content": {"image/png": {}}}})
def episode_image(
    db: DbDep,
    settings: SettingsDep,
    episode_id: Id,
    camera: Annotated[str, Query(min_length=1, max_length=64)] = "left",
    frame: Annotated[int, Query(ge=-10_000_000, le=10_000_000, description="Negative counts from the end.")] = 0,
    width: Annotated[int | None, Query(ge=8, le=4096, description="Scale down to this width (thumbnails).")] = None,
) -> Response:
    """PNG of one recorded camera image of the episode."""
    with db.read() as s:
        store_path = episodes.get(s, episode_id).store_path
    reader = episode_media.open_episode(settings.data_dir, store_path)
    png = episode_media.frame_png(reader, camera, frame, width)
    return Response(png, media_type="image/png", headers={"Cache-Control": "private, max-age=60"})


@router.get("/{episode_id}/replay")
def episode_replay(db: DbDep, settings: SettingsDep, episode_id: Id) -> EpisodeReplay:
    """Frame count, times, cameras, policy keypoints in pixels, the recorded outcome and, for a rollout, its
    evaluation and policy artifact, for the replay view."""
    with db.read() as s:
        store_path = episodes.get(s, episode_id).store_path
        rollout = episode_media.rollout_of(s, episode_id)
    reader = episode_media.open_episode(settings.data_dir, store_path)
    return EpisodeReplay.model_validate({**episode_media.replay(reader, settings.data_dir), **rollout})
