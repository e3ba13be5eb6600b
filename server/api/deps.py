"""Dependencies the routes share: the database, settings, the bearer-token check, pagination."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Path, Query, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.api.auth import request_authorized
from server.db.engine import Database
from server.schemas.common import MAX_PAGE, Pagination
from server.settings import Settings

MAX_ID = 2**63 - 1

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


def require_token(
    request: Request,
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """With a token configured, every request carries it: `Authorization: Bearer <token>` or the session cookie."""
    token = get_settings(request).api_token
    if token is None or request_authorized(request, token):
        return
    raise HTTPException(
        status.HTTP_401_UNAUTHORIZED,
        "missing or wrong token: send 'Authorization: Bearer <token>' or open the page with ?token=",
        headers={"WWW-Authenticate": "Bearer"},
    )


def pagination(
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE)] = 100,
) -> Pagination:
    return Pagination(offset=offset, limit=limit)


DbDep = Annotated[Database, Depends(get_db)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
PageDep = Annotated[Pagination, Depends(pagination)]
Id = Annotated[int, Path(ge=1, le=MAX_ID)]
