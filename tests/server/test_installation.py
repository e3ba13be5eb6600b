"""A data folder belongs to one database: the installation id in the database and the marker file in the folder
agree, or a worker (or any `vmc` verb) refuses to start and says what is wrong."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from sqlalchemy import select, update

from server import installation
from server.db.engine import Database
from server.db.models import Installation, Job
from server.installation import MARKER_NAME, InstallationMismatchError
from server.settings import Settings
from server.startup import prepare
from tests.vmc_in_process import vmc


def installation_id(db: Database) -> str:
    with db.read() as s:
        return s.scalars(select(Installation.installation_id)).one()


def test_the_first_start_writes_the_marker_with_the_databases_id(db: Database, settings: Settings) -> None:
    marker = json.loads((settings.data_dir / MARKER_NAME).read_text())
    assert marker["installation_id"] == installation_id(db)
    assert installation.check(db, settings.data_dir) == installation_id(db)  # and every later one agrees
    prepare(settings, db)


def test_a_folder_without_the_marker_is_refused_once_the_database_has_its_folder(
    db: Database, settings: Settings, tmp_path: Path
) -> None:
    unmounted = tmp_path / "not-the-share"  # e.g. a second machine where the shared folder is not mounted
    with pytest.raises(InstallationMismatchError) as refused:
        installation.check(db, unmounted)
    message = str(refused.value)
    assert str(unmounted) in message and installation_id(db) in message
    assert "no installation marker" in message and "mounted" in message and "VMC_DATA_DIR" in message
    assert not (unmounted / MARKER_NAME).exists()


def test_a_marker_of_another_installation_is_refused(db: Database, settings: Settings, tmp_path: Path) -> None:
    other = Settings(data_dir=tmp_path / "other", database_url=f"sqlite:///{tmp_path / 'other.db'}")
    other_db = Database.from_url(other.resolved_database_url)
    prepare(other, other_db)
    with pytest.raises(InstallationMismatchError) as refused:
        installation.check(db, other.data_dir)
    message = str(refused.value)
    assert installation_id(db) in message and installation_id(other_db) in message
    assert str(other.data_dir.resolve()) in message and "other.db" in message  # the folder's database, named
    other_db.engine.dispose()


def test_a_new_database_refuses_a_folder_that_holds_another_ones_data(tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    (data_dir / "episodes" / "reach_t").mkdir(parents=True)
    (data_dir / "episodes" / "reach_t" / "ep_1.zarr").write_text("an episode")
    settings = Settings(data_dir=data_dir, database_url=f"sqlite:///{tmp_path / 'new.db'}")
    db = Database.from_url(settings.resolved_database_url)
    with pytest.raises(InstallationMismatchError, match=r"holds data but no installation marker.*no jobs or episodes"):
        prepare(settings, db)
    assert not (data_dir / MARKER_NAME).exists()
    db.engine.dispose()


def test_an_installation_from_before_markers_gets_one(db: Database, settings: Settings) -> None:
    """A database and data folder that were used together before this version: both have data, no marker yet."""
    (settings.data_dir / MARKER_NAME).unlink()
    (settings.data_dir / "jobs" / "1").mkdir(parents=True)
    (settings.data_dir / "jobs" / "1" / "log.txt").write_text("ran")
    with db.write() as s:
        s.add(Job(kind="count"))
        s.execute(update(Installation).values(marker_written_at=None))
    prepare(settings, db)
    assert json.loads((settings.data_dir / MARKER_NAME).read_text())["installation_id"] == installation_id(db)


def test_vmc_worker_refuses_to_start_on_another_folder(db: Database, settings: Settings, tmp_path: Path) -> None:
    elsewhere = settings.model_copy(update={"data_dir": tmp_path / "elsewhere"})
    ran = vmc(elsewhere, "worker", "--once")
    assert ran.returncode == 2
    assert ran.stderr.startswith("vmc: error: the data folder") and str(tmp_path / "elsewhere") in ran.stderr
    ran = vmc(settings, "db", "upgrade")
    assert ran.returncode == 0 and f"installation {installation_id(db)}" in ran.stdout
