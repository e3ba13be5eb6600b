"""Metric series for plotting: each name's whole run, cut down on the server to a requested number of points.

A run of 20,000 steps logged every step is more points than a chart has pixels, and more rows than one page of
`GET /jobs/{id}/metrics` holds. Here the steps are cut into equal buckets and each bucket keeps its first, lowest,
highest and last point (the M4 rule of Jugel et al., VLDB 2014): a spike narrower than a bucket still shows, and
the curve still starts at the first step and ends at the last one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.db.models import Metric
from server.services import jobs

POINTS_PER_BUCKET = 4  # first, lowest, highest, last
READ_BATCH = 5000  # rows fetched at a time while streaming a long series


@dataclass
class _Bucket:
    """The M4 points of one bucket of steps, as (step, value)."""

    first: tuple[int, float]
    last: tuple[int, float]
    low: tuple[int, float]
    high: tuple[int, float]

    def add(self, point: tuple[int, float]) -> None:
        self.last = point
        if point[1] < self.low[1]:
            self.low = point
        if point[1] > self.high[1]:
            self.high = point

    def points(self) -> list[tuple[int, float]]:
        return sorted({self.first, self.low, self.high, self.last})


@dataclass
class Series:
    """One metric's points for a chart and what they stand for."""

    name: str
    count: int  # rows stored for this name (the whole run)
    first_step: int | None
    last_step: int | None
    steps: list[int] = field(default_factory=list)
    values: list[float] = field(default_factory=list)

    @property
    def downsampled(self) -> bool:
        return len(self.steps) < self.count


def names(session: Session, job_id: int, offset: int, limit: int) -> tuple[list[dict[str, Any]], int]:
    """The job's metric names with their row count and first and last step, by name."""
    jobs.get(session, job_id)
    query = (
        select(
            Metric.name,
            func.count().label("count"),
            func.min(Metric.step).label("first_step"),
            func.max(Metric.step).label("last_step"),
        )
        .where(Metric.job_id == job_id)
        .group_by(Metric.name)
    )
    total = session.scalar(select(func.count(func.distinct(Metric.name))).where(Metric.job_id == job_id)) or 0
    rows = session.execute(query.order_by(Metric.name).offset(offset).limit(limit)).all()
    return [dict(r._mapping) for r in rows], total


def series(session: Session, job_id: int, name: str, points: int) -> Series:
    """Metric `name` of job `job_id` over the whole run in at most `points` points (every row when it has fewer)."""
    jobs.get(session, job_id)
    where = (Metric.job_id == job_id) & (Metric.name == name)
    count, first, last = session.execute(
        select(func.count(), func.min(Metric.step), func.max(Metric.step)).where(where)
    ).one()
    out = Series(name, int(count), first, last)
    if not count:
        return out
    rows = session.execute(select(Metric.step, Metric.value).where(where).order_by(Metric.step)).yield_per(READ_BATCH)
    finite = ((int(step), float(value)) for step, value in rows if value is not None and math.isfinite(value))
    kept = list(finite) if count <= points else downsample(finite, int(first), int(last), points)
    out.steps = [s for s, _ in kept]
    out.values = [v for _, v in kept]
    return out


def downsample(rows: Any, first_step: int, last_step: int, points: int) -> list[tuple[int, float]]:
    """At most `points` of the (step, value) `rows` (ordered by step, within first_step..last_step): per bucket of
    steps its first, lowest, highest and last point."""
    buckets = max(1, points // POINTS_PER_BUCKET)
    span = last_step - first_step + 1
    kept: list[tuple[int, float]] = []
    current: _Bucket | None = None
    current_index = -1
    for point in rows:
        index = (point[0] - first_step) * buckets // span
        if current is not None and index == current_index:
            current.add(point)
            continue
        if current is not None:
            kept += current.points()
        current, current_index = _Bucket(point, point, point, point), index
    if current is not None:
        kept += current.points()
    return kept
