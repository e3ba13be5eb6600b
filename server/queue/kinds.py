"""Job kinds as typed objects: a name, a config model, a result model and a handler `run(config, ctx) -> result`.

A `JobCatalogue` lists the kinds a server runs; `server.jobs.catalogue` builds the project's. The API, the CLI and
the workers are handed a catalogue: nothing exists by import side effect.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from server.errors import InvalidInputError
from server.queue import offers

if TYPE_CHECKING:
    from server.queue.context import JobContext


class JobResult(BaseModel):
    """What a handler gives back; stored as the job row's `result`. Rows stored before a field existed still parse."""

    model_config = ConfigDict(extra="ignore")


C = TypeVar("C", bound=BaseModel)
R = TypeVar("R", bound=JobResult)


@dataclass(frozen=True)
class JobKind(Generic[C, R]):
    """One kind of job: what it is called, what it takes, what it gives back, and the code that runs it."""

    name: str
    config_model: type[C]
    result_model: type[R]
    handler: Callable[[C, JobContext], R]
    description: str
    # What a job of this kind needs of its worker, from its stored config; None: `default_needs`.
    needs: Callable[[dict[str, Any]], Iterable[str]] | None = None

    def needs_of(self, config: dict[str, Any]) -> tuple[str, ...]:
        """What a job of this kind with the stored (validated) `config` needs of its worker (`server.queue.offers`)."""
        return offers.parse(self.needs(config) if self.needs is not None else default_needs(config))

    def validate_config(self, config: dict[str, Any] | None) -> C:
        """Validate a submitted config; errors name the field as `config.<path>`."""
        try:
            return self.config_model.model_validate(config or {})
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in ("config", *first["loc"]))
            raise InvalidInputError(where, first["msg"]) from exc

    def run(self, config: C, ctx: JobContext) -> dict[str, Any]:
        """Run the handler; its result, checked against the result model, as the JSON the job row stores."""
        result = self.handler(config, ctx)
        if not isinstance(result, self.result_model):
            raise TypeError(
                f"the {self.name} handler returned {type(result).__name__}, not {self.result_model.__name__}"
            )
        return result.model_dump(mode="json")

    def parse_result(self, stored: dict[str, Any] | None) -> R | None:
        """A stored result as the result model (None for a job without one, or one stored in another shape)."""
        if stored is None:
            return None
        try:
            return self.result_model.model_validate(stored)
        except ValidationError:
            return None


def default_needs(config: dict[str, Any]) -> list[str]:
    """What a kind that declares no needs asks of its worker: `gpu` when its config's `device` asks for CUDA
    (`cuda`, `cuda:N`; `auto` runs wherever it lands)."""
    device = config.get("device")
    return ["gpu"] if isinstance(device, str) and device.startswith("cuda") else []


def renders(config: dict[str, Any]) -> list[str]:
    """The needs of a kind that renders the simulator's cameras (demonstrations with images, rollouts): `render`,
    and `gpu` as `default_needs` says."""
    return ["render", *default_needs(config)]


class JobCatalogue:
    """The job kinds one server knows, by name."""

    def __init__(self, kinds: Iterable[JobKind[Any, Any]]) -> None:
        self._kinds: dict[str, JobKind[Any, Any]] = {}
        for kind in kinds:
            if kind.name in self._kinds:
                raise ValueError(f"job kind {kind.name!r} listed twice")
            self._kinds[kind.name] = kind

    def get(self, name: str) -> JobKind[Any, Any]:
        """The kind called `name`; an unknown name is an input error on field `kind`."""
        try:
            return self._kinds[name]
        except KeyError:
            known = ", ".join(sorted(self._kinds)) or "none"
            raise InvalidInputError("kind", f"unknown job kind {name!r} (known: {known})") from None

    def __contains__(self, name: object) -> bool:
        return name in self._kinds

    @property
    def kinds(self) -> list[JobKind[Any, Any]]:
        """Every kind, sorted by name."""
        return [self._kinds[k] for k in sorted(self._kinds)]
