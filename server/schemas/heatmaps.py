"""Heatmap request and response schemas."""

from __future__ import annotations

from pydantic import Field

from server.schemas.common import MAX_ID, Strict, Submitted


class ImageRef(Submitted):
    episode_id: int = Field(ge=1, le=MAX_ID)
    frame: int = Field(ge=0, le=10_000_000)
    camera: str = Field(min_length=1, max_length=64)


class HeatmapSource(ImageRef):
    u: int = Field(ge=0, le=100_000, description="Column in the recorded image.")
    v: int = Field(ge=0, le=100_000, description="Row in the recorded image.")


class HeatmapTarget(ImageRef):
    pass


class HeatmapRequest(Submitted):
    model_artifact_id: int = Field(ge=1, le=MAX_ID, description="A `descriptor_model` artifact.")
    source: HeatmapSource
    targets: list[HeatmapTarget] = Field(min_length=1, max_length=32)
    sigma: float = Field(default=0.5, gt=0, le=100, description="Kernel width of exp(-d^2 / sigma^2).")
    include_png: bool = True


class TargetResult(HeatmapTarget):
    best_u: int
    best_v: int
    distance: float
    point_W: list[float] | None = Field(description="3D point of the best match (world frame) when depth exists.")
    overlay_png_base64: str | None = None


class HeatmapResponse(Strict):
    descriptor: list[float]
    targets: list[TargetResult]
