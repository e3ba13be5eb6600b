"""Evaluation and rollout schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from server.schemas.common import MAX_ID, JsonObject, Orm, Strict, Submitted


class RolloutCreate(Submitted):
    index: int = Field(ge=0, le=2**31 - 1)
    object_x: float = Field(ge=-100, le=100, allow_inf_nan=False)
    object_y: float = Field(ge=-100, le=100, allow_inf_nan=False)
    object_yaw_deg: float = Field(ge=-360, le=360, allow_inf_nan=False)
    success: bool
    translation_error_m: float | None = Field(default=None, ge=0, le=1e6, allow_inf_nan=False)
    rotation_error_deg: float | None = Field(default=None, ge=0, le=1e6, allow_inf_nan=False)
    termination: str = Field(default="", max_length=64)
    episode_id: int | None = Field(default=None, ge=1, le=MAX_ID)


class RolloutPublic(Orm):
    id: int
    evaluation_id: int
    index: int
    object_x: float
    object_y: float
    object_yaw_deg: float
    success: bool
    translation_error_m: float | None
    rotation_error_deg: float | None
    termination: str
    episode_id: int | None


class EvaluationCreate(Submitted):
    task_id: int = Field(ge=1, le=MAX_ID)
    job_id: int | None = Field(default=None, ge=1, le=MAX_ID)
    method: str = Field(default="", max_length=100)
    policy_artifact_id: int | None = Field(default=None, ge=1, le=MAX_ID)
    config: JsonObject = Field(default_factory=dict)
    rollouts: list[RolloutCreate] = Field(default_factory=list, max_length=10_000)


class EvaluationPublic(Orm):
    id: int
    task_id: int
    job_id: int | None
    method: str
    policy_artifact_id: int | None
    config: dict[str, Any]
    rollout_count: int
    success_count: int
    success_rate: float | None
    created_at: datetime
    updated_at: datetime


class SuccessMapPoint(Strict):
    index: int
    u: float
    v: float
    success: bool
    score: float
    translation_error_m: float | None
    rotation_error_deg: float | None
    x: float
    y: float
    yaw_deg: float
    rollout_id: int
    episode_id: int | None
    termination: str


class SuccessMapPublic(Strict):
    """One point per rollout at its initial configuration (u, v on `axes`), training configurations and hull."""

    evaluation_id: int
    task: str
    method: str
    status: str
    axes: dict[str, dict[str, str]]
    points: list[SuccessMapPoint]
    train: list[dict[str, float]]
    hull: list[list[float]]
    score_range: list[float]
    success_count: int
    rollout_count: int
    ci95: list[float]


class ComparisonRow(Strict):
    evaluation_id: int
    task: str
    method: str
    job_id: int | None
    policy_job_id: int | None
    status: str
    rollouts: int
    successes: int
    success_rate: float | None
    ci95: list[float] | None
    created_at: datetime


class ComparisonPublic(Strict):
    """The method comparison table: one row per evaluation, newest first."""

    task_id: int | None
    rows: list[ComparisonRow]
    count: int
