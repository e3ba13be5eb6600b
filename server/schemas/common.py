"""Shapes every list endpoint shares, and the checks every request body passes before anything is stored."""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, Generic, TypeVar, get_args

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, ValidationInfo, field_validator
from pydantic.fields import FieldInfo

T = TypeVar("T")

MAX_PAGE = 500
MAX_ID = 2**31 - 1  # ids and other INTEGER columns: 32 bits in PostgreSQL
MAX_JSON_INT = 2**63 - 1  # integers inside free-form JSON
MIN_INT = -(2**63)
MAX_JSON_DEPTH = 32  # nesting of free-form JSON (configs): deeper stops being readable (and serializable)
MAX_JSON_BYTES = 64 * 1024  # serialized size of one free-form JSON value


def text_problem(text: str) -> str | None:
    """Why `text` cannot be stored and sent back (a NUL or a lone surrogate), or None."""
    if "\x00" in text:
        return "contains a NUL character (\\u0000)"
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        return f"contains a lone surrogate (\\u{ord(text[exc.start]):04x}); send valid UTF-8 text"
    return None


def json_problem(value: Any) -> str | None:
    """Why free-form JSON `value` cannot be stored: too deep, too large, a non-finite number, an integer out of
    the database's range or unstorable text; None when it is fine. The message names where (`a.b.0`)."""
    stack: list[tuple[Any, str, int]] = [(value, "", 0)]
    while stack:
        item, path, depth = stack.pop()
        where = f" at {path}" if path else ""
        if isinstance(item, dict | list | tuple) and depth >= MAX_JSON_DEPTH:
            return f"nested deeper than {MAX_JSON_DEPTH} levels{where} (limit {MAX_JSON_DEPTH})"
        if isinstance(item, dict):
            for key, child in item.items():
                if not isinstance(key, str):
                    return f"key {key!r}{where} is not a string"
                if (problem := text_problem(key)) is not None:
                    return f"key{where} {problem}"
                stack.append((child, f"{path}.{key}" if path else key, depth + 1))
        elif isinstance(item, list | tuple):
            stack.extend((child, f"{path}.{i}" if path else str(i), depth + 1) for i, child in enumerate(item))
        elif isinstance(item, bool) or item is None:
            continue
        elif isinstance(item, int):
            if not MIN_INT <= item <= MAX_JSON_INT:
                return f"integer{where} is outside -2**63..2**63-1"
        elif isinstance(item, float):
            if not math.isfinite(item):
                return f"number{where} is {item} (only finite numbers)"
        elif isinstance(item, str):
            if (problem := text_problem(item)) is not None:
                return f"text{where} {problem}"
        else:
            return f"value{where} of type {type(item).__name__} is not JSON"
    size = len(json.dumps(value, ensure_ascii=False, allow_nan=False).encode("utf-8"))
    if size > MAX_JSON_BYTES:
        return f"is {size} bytes serialized (limit {MAX_JSON_BYTES})"
    return None


def _storable_json(value: dict[str, Any]) -> dict[str, Any]:
    if (problem := json_problem(value)) is not None:
        raise ValueError(problem)
    return value


JsonObject = Annotated[
    dict[str, Any],
    AfterValidator(_storable_json),
    Field(
        description=f"A JSON object: at most {MAX_JSON_DEPTH} levels deep and {MAX_JSON_BYTES} bytes, finite "
        "numbers, integers within -2**63..2**63-1."
    ),
]
DbId = Annotated[int, Field(ge=1, le=MAX_ID)]


class Page(BaseModel, Generic[T]):
    """One page of a list: `data` and the total `count` matching the filters."""

    data: list[T]
    count: int


def _names(value: Any) -> Any:
    """A comma-separated column ("gpu,render") as a list; lists and None as they are."""
    return [v for v in value.split(",") if v] if isinstance(value, str) else value


Names = Annotated[list[str], BeforeValidator(_names)]  # offers and needs (`server.queue.offers`)


class Orm(BaseModel):
    """Base of public schemas read from ORM objects."""

    model_config = ConfigDict(from_attributes=True)


class Strict(BaseModel):
    """Base of closed shapes: unknown fields are errors."""

    model_config = ConfigDict(extra="forbid")


def _scalar_types(annotation: Any) -> set[Any]:
    """The plain types inside an annotation (`int | None` -> {int, NoneType}; Annotated and unions unwrapped)."""
    args = get_args(annotation)
    if not args:
        return {annotation}
    return set().union(*(_scalar_types(a) for a in args if not isinstance(a, FieldInfo)))


class Submitted(Strict):
    """Base of request bodies: unknown fields, NaN / Infinity and text with a NUL or a lone surrogate are errors."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_for_a_number(cls, value: Any, info: ValidationInfo) -> Any:
        # pydantic's lax mode reads true / false as 1 / 0; a JSON client that sends a boolean for a number erred.
        if isinstance(value, bool) and info.field_name is not None:
            kinds = _scalar_types(cls.model_fields[info.field_name].annotation)
            if kinds & {int, float} and bool not in kinds:
                raise ValueError("a number is expected, not a boolean")
        return value

    @field_validator("*", mode="after")
    @classmethod
    def _storable_text(cls, value: Any) -> Any:
        if isinstance(value, str) and (problem := text_problem(value)) is not None:
            raise ValueError(problem)
        return value


class Pagination(BaseModel):
    offset: int = Field(default=0, ge=0, le=2**31 - 1)
    limit: int = Field(default=100, ge=1, le=MAX_PAGE)
