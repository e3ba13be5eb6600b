"""Benchmark runs: every `vmc bench` run's figures are kept, so that the dashboard can draw them across runs.

A figure is any number in the printed object, named by its path (`BenchRunPublic.numbers`). Figures compare only
between runs on the same machine at a similar `machine_reference_ms` (this machine's speed drifts by up to 2x within
a day), which the page shows with them.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.models import BenchRun
from server.services.paging import page


def record(session: Session, name: str, figures: dict[str, Any], commit: str) -> BenchRun:
    """Keep one run's printed figures."""
    run = BenchRun(name=name, figures=figures, commit=commit)
    session.add(run)
    session.flush()
    return run


def list_runs(session: Session, offset: int, limit: int, name: str | None = None) -> tuple[list[BenchRun], int]:
    """Runs newest first, optionally of one benchmark, and their count."""
    query = select(BenchRun)
    if name is not None:
        query = query.where(BenchRun.name == name)
    return page(session, query, offset, limit, BenchRun.id.desc())
