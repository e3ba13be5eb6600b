"""Camera frames read from recorded episodes, optionally resized (intrinsics scaled to match).

What a learner may use: RGB, depth, K, X_WC and the hand pose. Ground truth (object pose, label mask) is loaded
only when asked for, by evaluation and the ground-truth baselines.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from sim.episode_reader import EpisodeReader


@dataclass
class FrameImages:
    """One camera's view at one step of one episode."""

    episode: str
    index: int
    camera: str
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16, 0 = no reading
    K: np.ndarray  # (3, 3)
    X_WC: np.ndarray  # (4, 4)
    X_WE: np.ndarray  # (4, 4)
    X_WO: np.ndarray | None = None  # ground truth
    object_label: np.ndarray | None = None  # (H, W) bool, ground truth

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.rgb.shape[1], self.rgb.shape[0]

    def rgb_tensor(self) -> torch.Tensor:
        """(3, H, W) float in [0, 1]."""
        return torch.from_numpy(self.rgb).permute(2, 0, 1).float() / 255.0


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K for an image resized by (sx, sy), with pixel centres at integer coordinates."""
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return S @ K


def _resize(image: np.ndarray, size: tuple[int, int], mode: str) -> np.ndarray:
    w, h = size
    t = torch.from_numpy(np.ascontiguousarray(image)).float()
    t = t.permute(2, 0, 1)[None] if t.ndim == 3 else t[None, None]
    kwargs = {"align_corners": False} if mode == "bilinear" else {}
    out = F.interpolate(t, size=(h, w), mode=mode, **kwargs)[0]
    out = out.permute(1, 2, 0) if image.ndim == 3 else out[0]
    return out.round().clamp(0, np.iinfo(image.dtype).max).numpy().astype(image.dtype)


def load_frame(
    reader: EpisodeReader, index: int, camera: str, size: tuple[int, int] | None = None, ground_truth: bool = False
) -> FrameImages:
    """Frame `index` of `camera`, resized to `size` = (width, height) when given."""
    prefix = f"cameras/{camera}"
    keys = [f"{prefix}/rgb", f"{prefix}/depth_mm", f"{prefix}/K", f"{prefix}/X_WC", "X_WE"]
    if ground_truth:
        keys += ["ground_truth/X_WO", f"ground_truth/cameras/{camera}/label"]
    f = reader.frame(index, keys)
    rgb, depth, K = f[keys[0]], f[keys[1]], np.asarray(f[keys[2]], float)
    label = None
    if ground_truth:
        label = np.asarray(f[keys[6]]) == int(reader.attrs["labels"]["object"])
    if size is not None and size != (rgb.shape[1], rgb.shape[0]):
        sx, sy = size[0] / rgb.shape[1], size[1] / rgb.shape[0]
        rgb = _resize(rgb, size, "bilinear")
        depth = _resize(depth, size, "nearest")
        K = scale_intrinsics(K, sx, sy)
        if label is not None:
            label = _resize(label.astype(np.uint8), size, "nearest").astype(bool)
    return FrameImages(
        episode=str(reader.path),
        index=index if index >= 0 else len(reader) + index,
        camera=camera,
        rgb=rgb,
        depth_mm=depth,
        K=K,
        X_WC=np.asarray(f[keys[3]], float),
        X_WE=np.asarray(f[keys[4]], float),
        X_WO=np.asarray(f[keys[5]], float) if ground_truth else None,
        object_label=label,
    )


def open_episode(path: str | Path) -> EpisodeReader:
    """An episode reader; a clear error when the path is not an episode."""
    return EpisodeReader(path)
