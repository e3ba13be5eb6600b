"""Service-level errors; the API maps them to HTTP statuses (404, 409, 422)."""

from __future__ import annotations


class ServiceError(Exception):
    """Base class for errors a user can act on."""


class NotFoundError(ServiceError):
    """The named object does not exist (HTTP 404)."""

    def __init__(self, what: str, ident: object) -> None:
        super().__init__(f"{what} {ident} not found")
        self.what = what
        self.ident = ident


class ConflictError(ServiceError):
    """The request contradicts the current state (HTTP 409)."""


class InvalidInputError(ServiceError):
    """The request is well-formed but its content is wrong; `field` names where (HTTP 422), in the request's
    `location`: "body" or "query" (as FastAPI's own validation errors say)."""

    def __init__(self, field: str, message: str, location: str = "body") -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message
        self.location = location
