"""Count-and-page helper shared by list services."""

from __future__ import annotations

from typing import Any, TypeVar

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

T = TypeVar("T")


def page(session: Session, query: Select[T], offset: int, limit: int, *order: Any) -> tuple[list[T], int]:
    """Rows `offset..offset+limit` of `query` in `order`, and the total count."""
    total = session.scalar(select(func.count()).select_from(query.order_by(None).subquery())) or 0
    rows = list(session.scalars(query.order_by(*order).offset(offset).limit(limit)).all())
    return rows, total
