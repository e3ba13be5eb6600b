"""Artifacts: lookup and safe resolution of their files inside the data folder."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy.orm import Session

from server.db.models import Artifact
from server.errors import NotFoundError


def get(session: Session, artifact_id: int) -> Artifact:
    artifact = session.get(Artifact, artifact_id)
    if artifact is None:
        raise NotFoundError("artifact", artifact_id)
    return artifact


def resolve_file(data_dir: Path, relative: str) -> Path:
    """The file at `relative` under `data_dir`; anything that would escape the folder is "not found"."""
    root = data_dir.resolve()
    path = (root / relative).resolve()
    if not path.is_relative_to(root) or not path.is_file():
        raise NotFoundError("file", repr(relative))
    return path
