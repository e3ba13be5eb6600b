"""Episode schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from server.db.models import EpisodeSource, EpisodeSplit, EpisodeStatus
from server.schemas.common import MAX_ID, Orm, Strict, Submitted

Coordinate = Field(default=None, ge=-100.0, le=100.0, allow_inf_nan=False)
Yaw = Field(default=None, ge=-360.0, le=360.0, allow_inf_nan=False)


class EpisodeCreate(Submitted):
    """A new episode row; the server derives its store path (a client never chooses one)."""

    task_id: int = Field(ge=1, le=MAX_ID)
    source: EpisodeSource
    split: EpisodeSplit = EpisodeSplit.train
    status: EpisodeStatus = EpisodeStatus.recording
    success: bool | None = None
    frame_count: int = Field(default=0, ge=0, le=2**31 - 1)
    duration_s: float = Field(default=0.0, ge=0.0, le=1e7, allow_inf_nan=False)
    object_x: float | None = Coordinate
    object_y: float | None = Coordinate
    object_yaw_deg: float | None = Yaw
    seed: int | None = Field(default=None, ge=0, le=MAX_ID)


class EpisodeUpdate(Submitted):
    status: EpisodeStatus | None = None
    split: EpisodeSplit | None = None
    success: bool | None = None
    frame_count: int | None = Field(default=None, ge=0, le=2**31 - 1)
    duration_s: float | None = Field(default=None, ge=0.0, le=1e7, allow_inf_nan=False)


class EpisodePublic(Orm):
    id: int
    task_id: int
    status: EpisodeStatus
    source: EpisodeSource
    split: EpisodeSplit
    success: bool | None
    frame_count: int
    duration_s: float
    store_path: str
    object_x: float | None
    object_y: float | None
    object_yaw_deg: float | None
    seed: int | None
    created_at: datetime
    updated_at: datetime


class CameraInfo(Strict):
    name: str
    width: int
    height: int


class EpisodeReplay(Strict):
    """What the in-page replay needs; keypoints are (u, v) pixels per camera, per frame, per point."""

    frame_count: int
    time_s: list[float]
    cameras: list[CameraInfo]
    keypoints: dict[str, list[list[list[float] | None]]] | None = Field(
        description="Policy keypoints in pixels of each camera, per frame (None where behind the camera)."
    )
    keypoints_unit: list[list[list[float]]] | None = Field(
        description="2D policy keypoints in [-1, 1] when the episode recorded no images to draw them on."
    )
    has_keypoints: bool
    complete: bool
    attrs: dict[str, Any]
    evaluation_id: int | None = Field(default=None, description="The evaluation whose rollout this episode is.")
    policy_artifact_id: int | None = Field(
        default=None, description="The policy that drove the rollout (download: /artifacts/{id}/download)."
    )
