"""Public schema of benchmark runs."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from server.schemas.common import Orm


class BenchRunPublic(Orm):
    id: int
    name: str = Field(description="The benchmark: `vmc bench <name>`.")
    commit: str = Field(description="The code's commit when it ran.")
    created_at: datetime
    figures: dict[str, Any] = Field(description="The JSON object the run printed.")
    numbers: dict[str, float] = Field(description="Every number in `figures` by its dotted path, for plotting.")
