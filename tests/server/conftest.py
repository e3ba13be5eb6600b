"""API fixtures: the app in a TestClient, on the database of the `settings` fixture."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.db.engine import Database
from server.settings import Settings


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    """A client of a started app (migrated, seeded)."""
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture
def app_db(client: TestClient) -> Database:
    """The database the `client`'s app uses."""
    db: Database = client.app.state.db  # type: ignore[attr-defined]
    return db
