"""Shared fixtures: a real database (SQLite file, and PostgreSQL when VMC_TEST_DATABASE_URL names one)."""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import quote

# OpenMP threads that wait for work sleep instead of spinning: on a loaded machine (CI's, or workers beside the
# suite) spinning threads of two torch processes starve each other; the descriptor training test took 565 s spinning
# and 129 s sleeping, beside the same load. Set before torch loads (libgomp reads it then); subprocesses inherit it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest
from sqlalchemy import Engine, create_engine, delete, text
from sqlalchemy.engine import make_url

import ml  # noqa: F401  (keeps Triton out of the test process; see ml/__init__.py)
from server.db.engine import Database
from server.db.models import Installation
from server.services.tasks import seed_paper_tasks
from server.settings import Settings
from server.startup import ensure_database, prepare

PG_ENV = "VMC_TEST_DATABASE_URL"
# FastAPI's TestClient sends `Host: testserver`; the app answers only to hosts it is told of (server/api/auth.py).
os.environ.setdefault("VMC_ALLOWED_HOSTS", "testserver")


TERMINATE_OTHERS = text(
    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = :name AND pid <> pg_backend_pid()"
)
TABLES = text("SELECT tablename FROM pg_tables WHERE schemaname = 'public' AND tablename <> 'alembic_version'")


class MigratedTemplates:
    """One migrated, seeded database per backend, made on first use and handed to every test that asks for `db`:
    the migrations run once per test process instead of once per test (0.3-0.6 s each, 200-odd tests). SQLite:
    a copy of the template file. PostgreSQL: the one database, emptied before each test (every table truncated, ids
    restarted, the paper's tasks seeded again; creating and dropping a database per test costs more than migrating:
    DROP DATABASE waits for a checkpoint). Neither holds an installation row, so each test's `prepare` makes its own
    installation id and marker, as on a fresh database. Tests that ask only for `database_url` or `settings` still
    get an empty database."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self._sqlite: Path | None = None
        self._postgresql: Database | None = None
        self._admin: Engine | None = None
        self._name = ""

    def sqlite(self, to: Path) -> str:
        """A copy of the SQLite template at `to`; returns its URL."""
        if self._sqlite is None:
            self._sqlite = self.folder / "template.db"
            self._migrate(Database.from_url(f"sqlite:///{self._sqlite}")).engine.dispose()
        shutil.copyfile(self._sqlite, to)
        return f"sqlite:///{to}"

    def postgresql(self, base: str) -> str:
        """The migrated database on the server of `base`, as a fresh one; returns its URL."""
        if self._postgresql is None:
            self._admin = create_engine(base, isolation_level="AUTOCOMMIT")
            self._name = f"vmc_test_{uuid.uuid4().hex[:10]}"
            with self._admin.connect() as conn:
                conn.execute(text(f'CREATE DATABASE "{self._name}"'))
            url = make_url(base).set(database=self._name).render_as_string(hide_password=False)
            self._postgresql = self._migrate(Database.from_url(url))
            return url
        database = self._postgresql
        with database.engine.begin() as conn:  # what the last test left connected (a worker it started) goes
            conn.execute(TERMINATE_OTHERS, {"name": self._name})
            tables = ", ".join(f'"{t}"' for t in conn.scalars(TABLES))
            conn.execute(text(f"TRUNCATE {tables} RESTART IDENTITY CASCADE"))
        with database.write() as session:
            seed_paper_tasks(session)
        return database.engine.url.render_as_string(hide_password=False)

    def close(self) -> None:
        if self._postgresql is not None:
            self._postgresql.engine.dispose()
        if self._admin is not None:
            with self._admin.connect() as conn:
                conn.execute(text(f'DROP DATABASE IF EXISTS "{self._name}" WITH (FORCE)'))
            self._admin.dispose()

    def _migrate(self, database: Database) -> Database:
        url = database.engine.url.render_as_string(hide_password=False)
        ensure_database(Settings(data_dir=self.folder / f"data_{uuid.uuid4().hex[:6]}", database_url=url), database)
        with database.write() as session:
            session.execute(delete(Installation))
        return database


@pytest.fixture(scope="session")
def migrated_templates(tmp_path_factory: pytest.TempPathFactory) -> Iterator[MigratedTemplates]:
    templates = MigratedTemplates(tmp_path_factory.mktemp("database_templates"))
    yield templates
    templates.close()


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(
    request: pytest.FixtureRequest, tmp_path: Path, migrated_templates: MigratedTemplates
) -> Iterator[str]:
    """A fresh database: a SQLite file, or a private schema on the PostgreSQL server; where the test asks
    for `db`, a migrated one (`MigratedTemplates`)."""
    migrated = "db" in request.fixturenames
    if request.param == "sqlite":
        sqlite_file = tmp_path / "vmc.db"
        yield migrated_templates.sqlite(sqlite_file) if migrated else f"sqlite:///{sqlite_file}"
        return
    base = os.environ.get(PG_ENV)
    if not base:
        pytest.skip(f"PostgreSQL tests need {PG_ENV}=postgresql+psycopg://user@host:port/db")
    if migrated:
        yield migrated_templates.postgresql(base)
        return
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


@pytest.fixture(autouse=True)
def no_memory_claim_left() -> Iterator[None]:
    """A test that runs a preflight check outside a worker leaves no claim on this machine's memory (the processes
    of later tests, and job workers beside the suite, would count it as taken until it expires)."""
    from server.queue.memory import release_claim

    yield
    release_claim()
