"""Shapes every list endpoint shares."""

from __future__ import annotations

from typing import Generic, TypeVar

from pydantic import BaseModel, ConfigDict, Field

T = TypeVar("T")

MAX_PAGE = 500


class Page(BaseModel, Generic[T]):
    """One page of a list: `data` and the total `count` matching the filters."""

    data: list[T]
    count: int


class Orm(BaseModel):
    """Base of public schemas read from ORM objects."""

    model_config = ConfigDict(from_attributes=True)


class Strict(BaseModel):
    """Base of request bodies: unknown fields are errors."""

    model_config = ConfigDict(extra="forbid")


class Pagination(BaseModel):
    offset: int = Field(default=0, ge=0, le=2**31 - 1)
    limit: int = Field(default=100, ge=1, le=MAX_PAGE)
