"""Public schema of benchmark runs."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field, computed_field

from server.schemas.common import Orm


class BenchRunPublic(Orm):
    id: int
    name: str = Field(description="The benchmark: `vmc bench <name>`.")
    commit: str = Field(description="The code's commit when it ran.")
    created_at: datetime
    figures: dict[str, Any] = Field(description="The JSON object the run printed.")

    @computed_field(description="Every number in `figures` by its dotted path, for plotting.")  # type: ignore[prop-decorator]
    @property
    def numbers(self) -> dict[str, float]:
        return numeric_figures(self.figures)


def numeric_figures(figures: Any, prefix: str = "") -> dict[str, float]:
    """Every number in `figures` by its dotted path (list items by index); booleans are not numbers."""
    out: dict[str, float] = {}
    items: list[tuple[str, Any]]
    if isinstance(figures, dict):
        items = [(str(k), v) for k, v in figures.items()]
    elif isinstance(figures, list):
        items = [(str(i), v) for i, v in enumerate(figures)]
    else:
        return out
    for key, value in items:
        path = f"{prefix}.{key}" if prefix else key
        if isinstance(value, bool):
            continue
        if isinstance(value, int | float):
            out[path] = float(value)
        else:
            out.update(numeric_figures(value, path))
    return out
