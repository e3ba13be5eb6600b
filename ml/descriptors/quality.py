"""Correspondence quality against simulator ground truth: the gate a user checks before trusting descriptors.

Two cases, as Dense Object Nets reports them: (a) the other camera at the same time step, (b) a frame of another
episode with the object elsewhere (what a policy needs). For sampled object pixels of image A, the true match in
B comes from depth, camera poses and the true object poses; the network's best match is the B pixel nearest in
descriptor space. Reported: best-match pixel error (CDF over error / image diagonal, median, PCK at 1, 2.5 and
5 % of the diagonal), the fraction of B pixels closer in descriptor space than the true match, and the 3D error.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ml.correspondence.matches import backproject, find_correspondences, project
from ml.frames import FrameImages

PCK_THRESHOLDS = (0.01, 0.025, 0.05)
DepthFn = Callable[[FrameImages, np.ndarray], np.ndarray]


@dataclass
class CaseResult:
    """Errors of one case over all evaluated pixels."""

    name: str
    pixel_errors: list[float] = field(default_factory=list)  # / image diagonal
    fraction_closer: list[float] = field(default_factory=list)
    errors_3d_m: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """Median, PCK and means; `count` says how many pixels they rest on."""
        e = np.asarray(self.pixel_errors)
        if e.size == 0:
            return {"count": 0}
        e3 = np.asarray(self.errors_3d_m)
        return {
            "count": int(e.size),
            "median_error_over_diagonal": float(np.median(e)),
            "mean_error_over_diagonal": float(np.mean(e)),
            **{f"pck@{t * 100:g}%": float(np.mean(e <= t)) for t in PCK_THRESHOLDS},
            "median_fraction_closer": float(np.median(self.fraction_closer)),
            "median_3d_error_m": float(np.median(e3)) if e3.size else None,
            "cdf": _cdf(e),
        }


def _cdf(errors: np.ndarray, points: int = 21) -> dict[str, list[float]]:
    grid = np.linspace(0.0, 0.2, points)
    return {"error_over_diagonal": grid.round(4).tolist(), "fraction": [float(np.mean(errors <= g)) for g in grid]}


def _score_pixels(
    des_a: torch.Tensor,
    des_b: torch.Tensor,
    uv_a: np.ndarray,
    uv_b_true: np.ndarray,
    frame_b: FrameImages,
    result: CaseResult,
) -> None:
    """Best matches of A's pixels in B, against their true matches."""
    _, h, w = des_b.shape
    diagonal = float(np.hypot(w, h))
    d_a = des_a[:, uv_a[:, 1], uv_a[:, 0]].T  # (N, D)
    flat_b = des_b.reshape(des_b.shape[0], -1).T  # (H*W, D)
    dist = torch.cdist(d_a, flat_b)  # (N, H*W)
    best = dist.argmin(dim=1).numpy()
    best_uv = np.column_stack([best % w, best // w])
    true_index = uv_b_true[:, 1] * w + uv_b_true[:, 0]
    true_dist = dist[torch.arange(len(uv_a)), torch.as_tensor(true_index)]
    closer = (dist < true_dist[:, None]).float().mean(dim=1).numpy()
    result.pixel_errors.extend((np.linalg.norm(best_uv - uv_b_true, axis=1) / diagonal).tolist())
    result.fraction_closer.extend(closer.tolist())
    p_best, ok_best = backproject(frame_b.depth_mm, frame_b.K, frame_b.X_WC, best_uv)
    p_true, ok_true = backproject(frame_b.depth_mm, frame_b.K, frame_b.X_WC, uv_b_true)
    ok = ok_best & ok_true
    result.errors_3d_m.extend(np.linalg.norm(p_best[ok] - p_true[ok], axis=1).tolist())


def cross_view_case(
    pairs: Sequence[tuple[FrameImages, FrameImages]],
    describe: Callable[[FrameImages], torch.Tensor],
    pixels_per_pair: int,
    rng: np.random.Generator,
) -> CaseResult:
    """(a) The two cameras at the same time step: true matches from depth and camera poses."""
    result = CaseResult("cross_view")
    for a, b in pairs:
        uv = _object_pixels(a, pixels_per_pair, rng)
        m = find_correspondences(a.depth_mm, a.K, a.X_WC, b.depth_mm, b.K, b.X_WC, uv)
        keep = b.object_label[m.uv_b[:, 1], m.uv_b[:, 0]]
        if keep.sum() == 0:
            continue
        _score_pixels(describe(a), describe(b), m.uv_a[keep], m.uv_b[keep], b, result)
    return result


def cross_episode_case(
    pairs: Sequence[tuple[FrameImages, FrameImages]],
    describe: Callable[[FrameImages], torch.Tensor],
    pixels_per_pair: int,
    rng: np.random.Generator,
    occlusion_margin_m: float = 0.003,
) -> CaseResult:
    """(b) Frames of different episodes (the object moved): true matches through the true object poses."""
    result = CaseResult("cross_episode")
    for a, b in pairs:
        uv = _object_pixels(a, pixels_per_pair, rng)
        p_W, ok = backproject(a.depth_mm, a.K, a.X_WC, uv)
        uv, p_W = uv[ok], p_W[ok]
        X_WB_O = b.X_WO @ np.linalg.inv(a.X_WO)  # moves the object from its pose in A to its pose in B
        q_W = (X_WB_O[:3, :3] @ p_W.T).T + X_WB_O[:3, 3]
        uv_b, z_b = project(q_W, b.K, b.X_WC)
        px = np.round(uv_b).astype(int)
        h, w = b.depth_mm.shape
        inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h) & (z_b > 0)
        seen = np.zeros(len(px), bool)
        d_b = b.depth_mm[px[inside, 1], px[inside, 0]] / 1000.0
        seen[inside] = (d_b > 0) & (np.abs(d_b - z_b[inside]) < occlusion_margin_m + 0.002)
        seen &= np.where(inside, b.object_label[np.clip(px[:, 1], 0, h - 1), np.clip(px[:, 0], 0, w - 1)], False)
        if seen.sum() == 0:
            continue
        _score_pixels(describe(a), describe(b), uv[seen], px[seen], b, result)
    return result


def _object_pixels(frame: FrameImages, count: int, rng: np.random.Generator) -> np.ndarray:
    vs, us = np.nonzero(frame.object_label & (frame.depth_mm > 0))
    if len(us) == 0:
        return np.zeros((0, 2), int)
    pick = rng.choice(len(us), size=min(count, len(us)), replace=False)
    return np.column_stack([us[pick], vs[pick]])


def cdf_plot_png(summaries: dict[str, dict[str, Any]], title: str) -> bytes:
    """A PNG of the best-match error CDFs (one curve per case and model)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
    for label, s in summaries.items():
        if s.get("count"):
            ax.plot(s["cdf"]["error_over_diagonal"], s["cdf"]["fraction"], label=f"{label} (n={s['count']})")
    ax.set_xlabel("best-match pixel error / image diagonal")
    ax.set_ylabel("fraction of pixels")
    ax.set_xlim(0, 0.2)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
