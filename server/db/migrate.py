"""Apply Alembic migrations from `migrations/` programmatically (`vmc db upgrade`, and at server start)."""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import Connection, Engine

MIGRATIONS_DIR = Path(__file__).resolve().parents[1] / "migrations"
MIGRATION_LOCK_KEY = 0x766D63  # "vmc": the PostgreSQL advisory lock that migrations take


def alembic_config(url: str) -> Config:
    """An Alembic config pointing at the project's migrations and `url`."""
    if not (MIGRATIONS_DIR / "env.py").exists():
        raise FileNotFoundError(f"migrations folder not found at {MIGRATIONS_DIR}; reinstall the package")
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Bring the database behind `engine` to `revision` (default: the newest), in one transaction.

    On SQLite, foreign keys are off while the migrations run (a migration that rebuilds a table drops it, which
    would cascade into its children) and checked before the transaction commits.
    Commands started at once on a fresh database (two `vmc` commands, the server and its workers) migrate one
    after the other: the transaction holds SQLite's write lock from its BEGIN, or a PostgreSQL advisory lock, so
    the second one finds the first one's revision instead of creating the same tables.
    """
    cfg = alembic_config(engine.url.render_as_string(hide_password=False))
    with engine.execution_options(vmc_write=True).connect() as conn:
        sqlite = conn.dialect.name == "sqlite"
        if sqlite:  # the pragma is a no-op inside a transaction: set it on the driver's connection, before BEGIN
            _sqlite_pragma(conn, "PRAGMA foreign_keys=OFF")
        try:
            with conn.begin():
                if conn.dialect.name == "postgresql":
                    conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({MIGRATION_LOCK_KEY})")
                cfg.attributes["connection"] = conn
                command.upgrade(cfg, revision)
                if sqlite:
                    broken = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                    if broken:
                        raise RuntimeError(f"the migration left rows whose parents are missing: {broken[:10]}")
        finally:
            if sqlite:
                _sqlite_pragma(conn, "PRAGMA foreign_keys=ON")


def _sqlite_pragma(conn: Connection, statement: str) -> None:
    cursor = conn.connection.dbapi_connection.cursor()  # type: ignore[union-attr]
    try:
        cursor.execute(statement)
    finally:
        cursor.close()


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at, or None for an empty database."""
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()
