"""Rows written at an older revision of the schema, with only the columns it had: migration tests make them (the
models have more columns by now)."""

from __future__ import annotations

from sqlalchemy import MetaData, Table, insert
from sqlalchemy.orm import Session


def old_job(session: Session) -> int:
    """A queued `count` job with only the columns the database has at its revision; its id."""
    jobs = Table("jobs", MetaData(), autoload_with=session.connection())
    values = {"kind": "count", "config": {}, "status": "queued", "priority": 0, "attempts": 0, "max_attempts": 3}
    values |= {"cancel_requested": False, "progress": 0.0, "message": ""}
    return int(session.execute(insert(jobs).values(**values).returning(jobs.c.id)).scalar_one())
