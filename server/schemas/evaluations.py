"""Evaluation and rollout schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from server.schemas.common import Orm, Strict


class RolloutCreate(Strict):
    index: int = Field(ge=0, le=2**31 - 1)
    object_x: float = Field(ge=-100, le=100, allow_inf_nan=False)
    object_y: float = Field(ge=-100, le=100, allow_inf_nan=False)
    object_yaw_deg: float = Field(ge=-360, le=360, allow_inf_nan=False)
    success: bool
    translation_error_m: float | None = Field(default=None, ge=0, le=1e6, allow_inf_nan=False)
    rotation_error_deg: float | None = Field(default=None, ge=0, le=1e6, allow_inf_nan=False)
    termination: str = Field(default="", max_length=64)
    episode_id: int | None = Field(default=None, ge=1, le=2**63 - 1)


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


class EvaluationCreate(Strict):
    task_id: int = Field(ge=1, le=2**63 - 1)
    job_id: int | None = Field(default=None, ge=1, le=2**63 - 1)
    method: str = Field(default="", max_length=100)
    policy_artifact_id: int | None = Field(default=None, ge=1, le=2**63 - 1)
    config: dict[str, Any] = Field(default_factory=dict)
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
