"""Turn service errors into HTTP answers: 404, 409, 422 naming the field, 413, 503 when the database is busy.

Every answer is plain JSON whatever the request held: a validation error echoes its input with NaN / Infinity as
text and lone surrogates escaped, so that the error handler itself never fails on hostile input. `ERROR_RESPONSES`
documents these answers in the OpenAPI schema (every router declares them).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy.exc import IntegrityError, OperationalError
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.errors import ConflictError, InvalidInputError, NotFoundError

API_PREFIX = "/api/"
HTTP_METHODS = frozenset({"get", "put", "post", "delete", "options", "head", "patch", "trace"})
ECHO_DEPTH = 4  # how deep a validation error echoes the offending input
ECHO_ITEMS = 20  # items per list / object echoed
ECHO_CHARS = 200  # characters per string echoed


class ErrorMessage(BaseModel):
    """An error answer with one message."""

    detail: str


class FieldError(BaseModel):
    """One invalid field: where (`loc`, e.g. ["body", "config", "kind"]), why (`msg`) and what kind (`type`)."""

    loc: list[str | int]
    msg: str
    type: str
    input: Any = None
    ctx: dict[str, Any] | None = None


class FieldErrors(BaseModel):
    """A 422 answer: the invalid fields."""

    detail: list[FieldError]


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorMessage, "description": "The body cannot be read as JSON, or the Host is not served."},
    401: {"model": ErrorMessage, "description": "A token is configured and the request does not carry it."},
    403: {"model": ErrorMessage, "description": "A browser request sent from a page of another origin."},
    404: {"model": ErrorMessage, "description": "The object named in the path does not exist."},
    409: {"model": ErrorMessage, "description": "The request contradicts the current state."},
    413: {"model": ErrorMessage, "description": "The request body is larger than the server accepts."},
    422: {"model": FieldErrors, "description": "A field is invalid; `loc` names it, `msg` says why and the limit."},
    429: {"model": ErrorMessage, "description": "Too many wrong tokens from this address; retry after `Retry-After`."},
    503: {"model": ErrorMessage, "description": "The database is unavailable or busy; try again."},
}


def safe_json(value: Any, *, cut: bool = False, depth: int = 0) -> Any:
    """`value` made serializable as strict JSON: non-finite numbers as text, lone surrogates escaped; with `cut`,
    deep or long values are cut short (an error answer echoes what was sent, never all of it)."""
    if isinstance(value, str):
        text = value[:ECHO_CHARS] + "..." if cut and len(value) > ECHO_CHARS else value
        return text.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(value, bool | int) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if not isinstance(value, dict | list | tuple):
        return safe_json(str(value), cut=cut, depth=depth)
    if cut and depth >= ECHO_DEPTH:
        return "..."
    if isinstance(value, dict):
        items = list(value.items())[:ECHO_ITEMS] if cut else value.items()
        return {safe_json(str(k), cut=cut): safe_json(v, cut=cut, depth=depth + 1) for k, v in items}
    values = list(value)[:ECHO_ITEMS] if cut else value
    return [safe_json(v, cut=cut, depth=depth + 1) for v in values]


def _answer(content: Any, status_code: int) -> JSONResponse:
    return JSONResponse(safe_json(content), status_code=status_code)


def _field_error(error: Any) -> dict[str, Any]:
    """FastAPI's error entry with its input echoed in short and its context as text (it may hold an exception)."""
    out: dict[str, Any] = {
        "loc": [p if isinstance(p, int) else str(p) for p in error.get("loc", ())],
        "msg": str(error.get("msg", "")),
        "type": str(error.get("type", "")),
        "input": safe_json(error.get("input"), cut=True),
    }
    if error.get("ctx"):
        out["ctx"] = {str(k): v if isinstance(v, int | float | str) else str(v) for k, v in error["ctx"].items()}
    return out


@dataclass(frozen=True)
class _DeclaredPath:
    """One path of the OpenAPI schema: a regex for it, whether it is literal, each method's query parameters."""

    regex: re.Pattern[str]
    literal: bool
    queries: dict[str, frozenset[str]]  # method -> names of its query parameters
    lists: dict[str, frozenset[str]]  # method -> those that take several values (`?status=a&status=b`)


def _declared_paths(app: FastAPI) -> list[_DeclaredPath]:
    """Every path the app's OpenAPI schema declares (read once per app)."""
    table: list[_DeclaredPath] | None = getattr(app.state, "declared_paths", None)
    if table is None:
        table = [_declared(path, item) for path, item in app.openapi().get("paths", {}).items()]
        app.state.declared_paths = table
    return table


def _declared(path: str, item: dict[str, Any]) -> _DeclaredPath:
    operations = {m.upper(): op for m, op in item.items() if m in HTTP_METHODS}
    parameters = [p for op in operations.values() for p in op.get("parameters", [])]
    integers = {p["name"] for p in parameters if p.get("in") == "path" and p.get("schema", {}).get("type") == "integer"}
    parts = []
    for segment in path.split("/"):
        name = segment[1:-1] if segment.startswith("{") and segment.endswith("}") else None
        parts.append(re.escape(segment) if name is None else "[0-9]+" if name in integers else "[^/]+")
    queries = {
        method: frozenset(p["name"] for p in op.get("parameters", []) if p.get("in") == "query")
        for method, op in operations.items()
    }
    lists = {
        method: frozenset(p["name"] for p in op.get("parameters", []) if p.get("in") == "query" and _takes_list(p))
        for method, op in operations.items()
    }
    return _DeclaredPath(re.compile("/".join(parts) + "$"), "{" not in path, queries, lists)


def _takes_list(parameter: dict[str, Any]) -> bool:
    schema = parameter.get("schema", {})
    return any(s.get("type") == "array" for s in [schema, *schema.get("anyOf", [])])


def _declared_for(request: Request) -> list[_DeclaredPath]:
    """The declared paths the request's path matches: a literal path alone (`/evaluations/comparison`, not
    `/evaluations/{evaluation_id}`), else every templated one."""
    matches = [d for d in _declared_paths(request.app) if d.regex.match(request.url.path)]
    literal = [d for d in matches if d.literal]
    return literal[:1] or matches


def allowed_methods(request: Request) -> list[str]:
    """The methods the API serves at the request's path."""
    return sorted({method for d in _declared_for(request) for method in d.queries})


def reject_undeclared_query(request: Request) -> None:
    """A router dependency: a query parameter the route does not declare is an error (a typo such as
    `?staus=queued` would otherwise list everything), 422 naming it; so is a one-valued parameter given twice
    (`?name=a&name=b` would otherwise answer for the last alone)."""
    paths = _declared_for(request)
    declared = set().union(*(d.queries.get(request.method, frozenset()) for d in paths))
    lists = set().union(*(d.lists.get(request.method, frozenset()) for d in paths))
    for name in request.query_params:
        if name not in declared:
            known = ", ".join(sorted(declared)) or "none"
            raise InvalidInputError(name, f"unknown query parameter (this route takes: {known})", location="query")
        given = len(request.query_params.getlist(name))
        if given > 1 and name not in lists:
            raise InvalidInputError(name, f"given {given} times; this parameter takes one value", location="query")


DECLARED_QUERY_ONLY = [Depends(reject_undeclared_query)]  # every router's dependencies
BODILESS_METHODS = frozenset({"GET", "HEAD", "DELETE", "OPTIONS"})


def error_location(request: Request, exc: InvalidInputError) -> list[str | int]:
    """Where the invalid value was sent. A service names fields as its own model does ("source.frame" of an image
    reference) and says "body" by default; a request without a body sent that value as a query parameter, so the
    location becomes the query parameter the field ends in (`["query", "frame"]`)."""
    parts: list[str | int] = list(exc.field.split("."))
    if exc.location != "body" or request.method not in BODILESS_METHODS:
        return [exc.location, *parts]
    declared = set().union(*(d.queries.get(request.method, frozenset()) for d in _declared_for(request)))
    for i, part in enumerate(parts):
        if part in declared:
            return ["query", *parts[i:]]
    return [exc.location, *parts]


def install_error_handlers(app: FastAPI) -> None:
    """Register the mapping from service errors to HTTP statuses."""

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, exc: HTTPException) -> JSONResponse:
        headers, status_code, detail = dict(exc.headers or {}), exc.status_code, exc.detail
        if status_code in (404, 405) and request.url.path.startswith(API_PREFIX):
            # The web pages' mount at / answers what no API route took: 404 or 405 with its own Allow. Answer
            # for the API instead: 405 naming every method the path serves, or 404 where it serves none.
            methods = allowed_methods(request)
            if request.method not in methods:
                status_code, detail = (405, "Method Not Allowed") if methods else (404, "Not Found")
                headers.pop("Allow", None)
                if methods:
                    headers["Allow"] = ", ".join(methods)
        response = _answer({"detail": detail}, status_code)
        response.headers.update(headers)
        return response

    @app.exception_handler(RequestValidationError)
    async def invalid_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
        return _answer({"detail": [_field_error(e) for e in exc.errors()]}, 422)

    @app.exception_handler(NotFoundError)
    async def not_found(_request: Request, exc: NotFoundError) -> JSONResponse:
        return _answer({"detail": str(exc)}, 404)

    @app.exception_handler(ConflictError)
    async def conflict(_request: Request, exc: ConflictError) -> JSONResponse:
        return _answer({"detail": str(exc)}, 409)

    @app.exception_handler(InvalidInputError)
    async def invalid(request: Request, exc: InvalidInputError) -> JSONResponse:
        loc = error_location(request, exc)
        return _answer({"detail": [{"loc": loc, "msg": exc.message, "type": "value_error"}]}, 422)

    @app.exception_handler(IntegrityError)
    async def integrity(_request: Request, exc: IntegrityError) -> JSONResponse:
        return _answer({"detail": f"conflicts with existing data: {exc.orig}"}, 409)

    @app.exception_handler(OperationalError)
    async def busy(_request: Request, exc: OperationalError) -> JSONResponse:
        return _answer({"detail": f"database unavailable: {exc.orig}"}, 503)


class BodySizeLimit:
    """ASGI middleware: bodies over `max_bytes` get 413 before any route sees them."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes):
            await self._reject(scope, receive, send)
            return
        chunks: list[Message] = []
        size = 0
        while True:
            message = await receive()
            chunks.append(message)
            if message["type"] != "http.request":
                break
            size += len(message.get("body", b""))
            if size > self.max_bytes:
                await self._reject(scope, receive, send)
                return
            if not message.get("more_body", False):
                break

        async def replay() -> Message:
            return chunks.pop(0) if chunks else await receive()

        await self.app(scope, replay, send)

    async def _reject(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = JSONResponse({"detail": f"request body larger than {self.max_bytes} bytes"}, status_code=413)
        await response(scope, receive, send)
