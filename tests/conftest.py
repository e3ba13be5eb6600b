"""Shared fixtures: a real database (SQLite file, and PostgreSQL when VMC_TEST_DATABASE_URL names one)."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import quote

# OpenMP threads that wait for work sleep instead of spinning: on a loaded machine (CI's, or workers beside the
# suite) spinning threads of two torch processes starve each other; the descriptor training test took 565 s spinning
# and 129 s sleeping, beside the same load. Set before torch loads (libgomp reads it then); subprocesses inherit it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest
from sqlalchemy import create_engine, text

import ml  # noqa: F401  (keeps Triton out of the test process; see ml/__init__.py)
from server.db.engine import Database
from server.settings import Settings
from server.startup import prepare

PG_ENV = "VMC_TEST_DATABASE_URL"
# FastAPI's TestClient sends `Host: testserver`; the app answers only to hosts it is told of (server/api/auth.py).
os.environ.setdefault("VMC_ALLOWED_HOSTS", "testserver")


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A fresh, empty database: a SQLite file, or a private schema on the PostgreSQL server."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'vmc.db'}"
        return
    base = os.environ.get(PG_ENV)
    if not base:
        pytest.skip(f"PostgreSQL tests need {PG_ENV}=postgresql+psycopg://user@host:port/db")
    schema = f"vmc_test_{uuid.uuid4().hex[:10]}"
    admin = create_engine(base)
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    sep = "&" if "?" in base else "?"
    yield f"{base}{sep}options={quote(f'-csearch_path={schema}')}"
    with admin.begin() as conn:
        conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
    admin.dispose()


@pytest.fixture
def settings(tmp_path: Path, database_url: str) -> Settings:
    """Settings for one test: its own data folder and database, short leases so expiry tests are quick."""
    return Settings(
        data_dir=tmp_path / "data",
        database_url=database_url,
        worker_lease_seconds=3.0,
        worker_heartbeat_seconds=0.3,
        worker_poll_seconds=0.05,
    )


@pytest.fixture
def db(settings: Settings) -> Iterator[Database]:
    """The migrated, seeded database of `settings`."""
    database = Database.from_url(settings.resolved_database_url)
    prepare(settings, database)
    yield database
    database.engine.dispose()


def worker_env(settings: Settings) -> dict[str, str]:
    """Environment for a `vmc worker` subprocess using `settings`."""
    from server.supervisor import settings_env

    return settings_env(settings)


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """torch on one thread, here and in the processes this module starts (OMP_NUM_THREADS): runs compared step by
    step must sum in the same order, and training amplifies a last-bit difference into a different run."""
    import torch

    threads, env = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    yield
    torch.set_num_threads(threads)
    if env is None:
        os.environ.pop("OMP_NUM_THREADS", None)
    else:
        os.environ["OMP_NUM_THREADS"] = env
