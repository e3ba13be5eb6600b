"""Task schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from server.db.models import TaskKind
from server.schemas.common import JsonObject, Orm, Submitted

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\- ]*$"


class TaskCreate(Submitted):
    name: str = Field(min_length=1, max_length=100, pattern=NAME_PATTERN)
    kind: TaskKind
    config: JsonObject = Field(
        default_factory=dict, description="The task's definition (sim.tasks.TaskConfig); `kind` defaults to the task's."
    )
    description: str = Field(default="", max_length=10_000)


class TaskUpdate(Submitted):
    name: str | None = Field(default=None, min_length=1, max_length=100, pattern=NAME_PATTERN)
    config: JsonObject | None = Field(default=None, description="Replaces the whole config (validated as on create).")
    description: str | None = Field(default=None, max_length=10_000)


class TaskPublic(Orm):
    id: int
    name: str
    kind: TaskKind
    config: dict[str, Any]
    description: str
    created_at: datetime
    updated_at: datetime
