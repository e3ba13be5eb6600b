"""Artifact routes: metadata and download (never outside the data folder)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import FileResponse

from server.api.deps import DbDep, Id, SettingsDep
from server.api.errors import DECLARED_QUERY_ONLY, ERROR_RESPONSES
from server.schemas.jobs import ArtifactPublic
from server.services import artifacts

router = APIRouter(prefix="/artifacts", tags=["artifacts"], responses=ERROR_RESPONSES, dependencies=DECLARED_QUERY_ONLY)


@router.get("/{artifact_id}")
def get_artifact(db: DbDep, artifact_id: Id) -> ArtifactPublic:
    with db.read() as s:
        return ArtifactPublic.model_validate(artifacts.get(s, artifact_id))


@router.get("/{artifact_id}/download", response_class=FileResponse)
def download_artifact(db: DbDep, settings: SettingsDep, artifact_id: Id) -> FileResponse:
    with db.read() as s:
        artifact = artifacts.get(s, artifact_id)
    path = artifacts.resolve_file(settings.data_dir, artifact.path)
    return FileResponse(path, filename=path.name)
