"""What one client's correspondence explorer holds: the source image read from an episode, the heatmap targets,
and each click's answer."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from server.schemas.heatmaps import HeatmapResponse
from server.services.inspection_catalog import EpisodeChoice, ModelChoice
from sim.episode_reader import EpisodeReader


@dataclass
class TargetRef:
    episode_id: int
    frame: int
    camera: str

    def text(self) -> str:
        return f"episode {self.episode_id} frame {self.frame} {self.camera}"


@dataclass
class ClickResult:
    """What one click showed: per model label (A, B), the service's answer; the source pixel's 3D point."""

    seq: int
    u: int
    v: int
    responses: dict[str, HeatmapResponse]
    targets: list[TargetRef]
    source_point_W: np.ndarray | None
    elapsed_s: float


@dataclass
class SourceImage:
    """The image a user clicks: one camera of one frame of a recorded episode, with its depth and calibration."""

    reader: EpisodeReader
    episode: EpisodeChoice
    frame: int
    camera: str
    rgb: np.ndarray
    depth_mm: np.ndarray
    K: np.ndarray
    X_WC: np.ndarray


@dataclass
class ExplorerState:
    models: list[ModelChoice] = field(default_factory=list)
    episodes: list[EpisodeChoice] = field(default_factory=list)
    source: SourceImage | None = None
    extra_targets: list[TargetRef] = field(default_factory=list)
    last_pixel: tuple[int, int] | None = None
    seq: int = 0
    last: ClickResult | None = None


def read_source(reader: EpisodeReader, episode: EpisodeChoice, index: int, camera: str) -> SourceImage:
    """Frame `index` of `camera` in the episode, as a source image."""
    p = f"cameras/{camera}"
    f = reader.frame(index, [f"{p}/rgb", f"{p}/depth_mm", f"{p}/K", f"{p}/X_WC"])
    return SourceImage(
        reader, episode, index, camera, f[f"{p}/rgb"][..., :3], f[f"{p}/depth_mm"], f[f"{p}/K"], f[f"{p}/X_WC"]
    )
