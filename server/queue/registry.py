"""Job kinds register by name with a pydantic config model and a handler `run(config, ctx)`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ValidationError

from server.errors import InvalidInputError

if TYPE_CHECKING:
    from server.queue.context import JobContext

Handler = Callable[[Any, "JobContext"], dict[str, Any] | None]


@dataclass(frozen=True)
class JobKind:
    """A registered kind: its name, config model, handler and a one-line description."""

    name: str
    config_model: type[BaseModel]
    handler: Handler
    description: str

    def validate_config(self, config: dict[str, Any] | None) -> BaseModel:
        """Validate a submitted config; errors name the field as `config.<path>`."""
        try:
            return self.config_model.model_validate(config or {})
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in ("config", *first["loc"]))
            raise InvalidInputError(where, first["msg"]) from exc


_KINDS: dict[str, JobKind] = {}


def register(name: str, config_model: type[BaseModel], description: str) -> Callable[[Handler], Handler]:
    """Decorator: register `handler` as the job kind `name`."""

    def wrap(handler: Handler) -> Handler:
        if name in _KINDS and _KINDS[name].handler is not handler:
            raise ValueError(f"job kind {name!r} registered twice")
        _KINDS[name] = JobKind(name, config_model, handler, description)
        return handler

    return wrap


def load_builtin_kinds() -> None:
    """Import the modules that register the project's job kinds."""
    import server.jobs  # noqa: F401


def get_kind(name: str) -> JobKind:
    """The kind called `name`; an unknown name is an input error on field `kind`."""
    load_builtin_kinds()
    try:
        return _KINDS[name]
    except KeyError:
        known = ", ".join(sorted(_KINDS)) or "none"
        raise InvalidInputError("kind", f"unknown job kind {name!r} (known: {known})") from None


def all_kinds() -> list[JobKind]:
    """Every registered kind, sorted by name."""
    load_builtin_kinds()
    return [_KINDS[k] for k in sorted(_KINDS)]
