"""One installation is one database and one data folder; a process pointed at a data folder that is not its
database's refuses to start, before it writes anything there.

The database holds an installation id (the `installation` row, made by migration 0007); the data folder holds a
marker file, `installation.json`, with the same id. Many machines that share a PostgreSQL database and a data
folder on a network file system all find the same id in both. `check` runs wherever the database is made ready
(`vmc db upgrade`, `vmc serve`, `vmc worker`, every verb that opens the database):

| database        | marker in the folder | folder                     | outcome                                   |
|-----------------|----------------------|----------------------------|-------------------------------------------|
| any             | same id              |                            | ok                                        |
| any             | another id           |                            | refused: the folder is another database's |
| no folder yet   | none                 | empty                      | marker written: a new installation        |
| no folder yet   | none                 | data, database has data    | marker written: from before markers       |
| no folder yet   | none                 | data, database has none    | refused: the data is another database's   |
| has its folder  | none                 | any                        | refused: the shared folder is elsewhere   |

"No folder yet": no marker has been written for this database (`installation.marker_written_at` is null). Once one
has, a folder without a marker, empty or not, is not that folder: on a second machine, most often the shared
folder not mounted (an empty local folder in its place).
"""

from __future__ import annotations

import json
import os
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.db.base import utcnow
from server.db.engine import Database
from server.db.models import Episode, Installation, Job
from server.errors import ServiceError

MARKER_NAME = "installation.json"


class InstallationMismatchError(ServiceError):
    """The data folder is not the database's: a worker or server started with it would mix two installations."""


@dataclass(frozen=True)
class Where:
    """The database and data folder of one process, as the messages name them."""

    database: str  # its URL without password
    data_dir: Path
    sqlite_file: Path | None  # the database's own file, when it is SQLite

    @property
    def marker(self) -> Path:
        return self.data_dir / MARKER_NAME


def check(db: Database, data_dir: Path) -> str:
    """Make sure `data_dir` is `db`'s data folder (see the module's table), writing its marker on first use;
    returns the installation id. Raises `InstallationMismatchError` with what is wrong and what to do."""
    url = db.engine.url
    sqlite_file = Path(url.database).resolve() if db.is_sqlite and url.database else None
    where = Where(url.render_as_string(hide_password=True), data_dir.resolve(), sqlite_file)
    try:
        with db.write() as session:
            return _check(session, where)
    except IntegrityError:  # another process made the missing row at the same moment: theirs stands
        with db.write() as session:
            return _check(session, where)


def _check(session: Session, where: Where) -> str:
    row = session.scalars(select(Installation).where(Installation.id == 1).with_for_update()).first()
    if row is None:  # deleted by hand: make another (the marker, if any, then disagrees and says so)
        row = Installation(id=1, installation_id=str(uuid.uuid4()))
        session.add(row)
        session.flush()
    marker = read_marker(where.marker)
    if marker is not None:
        marked = str(marker.get("installation_id", ""))
        if marked != row.installation_id:
            raise InstallationMismatchError(_other_folder(where, row.installation_id, marker))
        if row.marker_written_at is None:
            row.marker_written_at = utcnow()
        return row.installation_id
    if row.marker_written_at is not None:
        raise InstallationMismatchError(_folder_elsewhere(where, row.installation_id))
    if folder_has_data(where) and not database_has_data(session):
        raise InstallationMismatchError(_foreign_data(where, row.installation_id))
    write_marker(where, row.installation_id)
    row.marker_written_at = utcnow()
    return row.installation_id


def read_marker(path: Path) -> dict[str, Any] | None:
    """The marker file's content, None when there is none; an unreadable one is refused (never overwritten)."""
    try:
        content = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise InstallationMismatchError(
            f"the data folder's installation marker {path} cannot be read ({exc}); restore it, or remove it if this "
            "folder really is this database's"
        ) from exc
    if not isinstance(content, dict):
        raise InstallationMismatchError(f"the installation marker {path} is not a JSON object; restore it")
    return content


def write_marker(where: Where, installation_id: str) -> None:
    """Write the marker atomically (a temporary file in the folder, fsync, rename)."""
    where.data_dir.mkdir(parents=True, exist_ok=True)
    content = {"installation_id": installation_id, "database": where.database, "created_at": utcnow().isoformat()}
    fd, tmp = tempfile.mkstemp(dir=where.data_dir, prefix=f".{MARKER_NAME}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(content, f, indent=2)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, where.marker)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def folder_has_data(where: Where) -> bool:
    """Whether the data folder holds any file besides the marker and the SQLite database's own files."""
    own = {where.marker}
    if where.sqlite_file is not None:
        own |= {where.sqlite_file.with_name(where.sqlite_file.name + s) for s in ("", "-wal", "-shm", "-journal")}
    for root, _dirs, files in os.walk(where.data_dir):
        for name in files:
            path = Path(root) / name
            if path not in own and not name.startswith(f".{MARKER_NAME}."):
                return True
    return False


def database_has_data(session: Session) -> bool:
    """Whether the database holds jobs or episodes (the tasks every database is seeded with do not count)."""
    return any(session.scalar(select(model.id).limit(1)) is not None for model in (Job, Episode))


def _other_folder(where: Where, installation_id: str, marker: dict[str, Any]) -> str:
    return (
        f"the data folder {where.data_dir} belongs to installation {marker.get('installation_id')} (its marker "
        f"{where.marker} names database {marker.get('database', '?')}), but the database {where.database} is "
        f"installation {installation_id}. Set VMC_DATA_DIR to this database's data folder (on this machine: where "
        "the shared folder is mounted), or VMC_DATABASE_URL to the folder's database."
    )


def _folder_elsewhere(where: Where, installation_id: str) -> str:
    return (
        f"the data folder {where.data_dir} has no installation marker ({MARKER_NAME}), but the database "
        f"{where.database} (installation {installation_id}) already has a data folder with one. Is the shared data "
        "folder mounted here? Set VMC_DATA_DIR to it. A new installation needs a new database."
    )


def _foreign_data(where: Where, installation_id: str) -> str:
    return (
        f"the data folder {where.data_dir} holds data but no installation marker ({MARKER_NAME}), and the database "
        f"{where.database} (installation {installation_id}) holds no jobs or episodes: that data was made with "
        "another database. Set VMC_DATABASE_URL to that database, or VMC_DATA_DIR to an empty folder."
    )
