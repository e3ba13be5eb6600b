"""Dependencies the routes share: the database, settings, the bearer-token check, pagination."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Path, Query, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.api.auth import UNAUTHORIZED, authenticate, too_many_attempts
from server.db.engine import Database
from server.queue.kinds import JobCatalogue
from server.schemas.common import MAX_ID, MAX_PAGE, Pagination
from server.settings import Settings

_bearer = HTTPBearer(
    auto_error=False,
    description="Required on every route when VMC_API_TOKEN is set (or the session cookie set by `/?token=`).",
)


def get_db(request: Request) -> Database:
    db: Database = request.app.state.db
    return db


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_catalogue(request: Request) -> JobCatalogue:
    catalogue: JobCatalogue = request.app.state.catalogue
    return catalogue


def require_token(
    request: Request,
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """With a token configured, every request carries it: `Authorization: Bearer <token>` or the session cookie."""
    if get_settings(request).api_token is None or getattr(request.state, "authenticated", False):
        return  # no token, or the access middleware already checked this request
    verdict = authenticate(request)
    if verdict.ok:
        return
    if verdict.retry_after_s is not None:
        detail, headers = too_many_attempts(verdict.retry_after_s)
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, detail, headers=headers)
    raise HTTPException(status.HTTP_401_UNAUTHORIZED, UNAUTHORIZED, headers={"WWW-Authenticate": "Bearer"})


def pagination(
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE)] = 100,
) -> Pagination:
    return Pagination(offset=offset, limit=limit)


DbDep = Annotated[Database, Depends(get_db)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
CatalogueDep = Annotated[JobCatalogue, Depends(get_catalogue)]
PageDep = Annotated[Pagination, Depends(pagination)]
Id = Annotated[int, Path(ge=1, le=MAX_ID)]
# A name to filter by (job kind, method, metric): bounded, and without the NUL that PostgreSQL text refuses.
NameQuery = Annotated[str, Query(min_length=1, max_length=100, pattern=r"^[^\x00]*$")]
