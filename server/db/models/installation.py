"""`installation`: the one row that names this installation, so that a worker can tell its data folder is this
database's (the folder holds a marker file with the same id; see server/installation.py)."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import String
from sqlalchemy.orm import Mapped, mapped_column

from server.db.base import Base, utcnow


class Installation(Base):
    __tablename__ = "installation"

    id: Mapped[int] = mapped_column(primary_key=True)  # always 1: there is one row
    installation_id: Mapped[str] = mapped_column(String(36))  # a uuid4, also in the data folder's marker file
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    # When a data folder got the marker: from then on a folder without one is not this installation's.
    marker_written_at: Mapped[datetime | None] = mapped_column(default=None)
