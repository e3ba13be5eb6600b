"""Heatmap routes: `POST /heatmaps` (click a pixel) and `GET /descriptor-images` (what the network sees)."""

from __future__ import annotations

from fastapi import APIRouter, Query
from fastapi.responses import Response

from server.api.deps import DbDep, SettingsDep
from server.api.errors import DECLARED_QUERY_ONLY, ERROR_RESPONSES
from server.schemas.common import MAX_ID
from server.schemas.heatmaps import HeatmapRequest, HeatmapResponse, ImageRef
from server.services.heatmaps import service_for

router = APIRouter(tags=["correspondence"], responses=ERROR_RESPONSES, dependencies=DECLARED_QUERY_ONLY)


@router.post("/heatmaps")
def heatmaps(db: DbDep, settings: SettingsDep, body: HeatmapRequest) -> HeatmapResponse:
    """Best matches (and PNG overlays) of the source pixel's descriptor in each target image."""
    return service_for(db, settings.data_dir, settings.device).heatmaps(body)


@router.get("/descriptor-images", response_class=Response, responses={200: {"content": {"image/png": {}}}})
def descriptor_image(
    db: DbDep,
    settings: SettingsDep,
    model_artifact_id: int = Query(ge=1, le=MAX_ID),
    episode_id: int = Query(ge=1, le=MAX_ID),
    frame: int = Query(ge=0, le=10_000_000),
    camera: str = Query(min_length=1, max_length=64, pattern=r"^[^\x00]*$"),  # no NUL, as ImageRef refuses
) -> Response:
    """False-colour PNG of a descriptor image (first three channels, or PCA to three)."""
    ref = ImageRef(episode_id=episode_id, frame=frame, camera=camera)
    png = service_for(db, settings.data_dir, settings.device).descriptor_png(model_artifact_id, ref)
    return Response(png, media_type="image/png")
