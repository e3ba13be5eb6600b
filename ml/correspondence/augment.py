"""Random rotation, scale and shear of an image together with its correspondences.

An affine warp is a 2x3 matrix M mapping a pixel (u, v) of the original image to (u', v') = M [u, v, 1] in the
warped one (integer coordinates are pixel centres). `warp_image` samples the original at M^-1 of every output
pixel with `grid_sample`, and `warp_points` applies M itself, so an image and its points stay consistent by
construction. Image sizes are given as `size_wh` = (width, height), in the order of (u, v). Correspondences
are computed on the unwarped views first (they need the original depth and intrinsics), then both sides are
warped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from ml.correspondence.matches import Matches

Interpolation = Literal["bilinear", "nearest"]


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the random affine warp; each parameter is drawn uniformly in its range."""

    rotation_deg: float = 15.0  # rotation in [-r, r]
    scale_range: tuple[float, float] = (0.8, 1.2)
    shear_deg: float = 10.0  # shear angles along u and along v, each in [-s, s]
    translate_fraction: float = 0.0  # shift in [-t, t] of the image size, along u and v

    def __post_init__(self) -> None:
        lo, hi = self.scale_range
        if not 0 < lo <= hi:
            raise ValueError(f"scale_range must satisfy 0 < low <= high, got {self.scale_range}")
        if not 0 <= self.rotation_deg <= 180:
            raise ValueError(f"rotation_deg must be in [0, 180], got {self.rotation_deg}")
        if not 0 <= self.shear_deg < 45:
            raise ValueError(f"shear_deg must be in [0, 45), got {self.shear_deg}")
        if not 0 <= self.translate_fraction < 1:
            raise ValueError(f"translate_fraction must be in [0, 1), got {self.translate_fraction}")


def affine_matrix(
    size_wh: tuple[int, int],
    rotation_deg: float = 0.0,
    scale: float = 1.0,
    shear_deg: tuple[float, float] = (0.0, 0.0),
    translate_px: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """The 2x3 warp about the image centre: shear, then scale, then rotation, then translation (u, v).

    `size_wh` is (width, height), in the order of (u, v). A positive rotation turns the image content
    counter-clockwise as displayed (v points down).
    """
    W, H = size_wh
    c = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    a = math.radians(rotation_deg)
    rotation = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    shear = np.array([[1.0, math.tan(math.radians(shear_deg[0]))], [math.tan(math.radians(shear_deg[1])), 1.0]])
    A = rotation @ (scale * shear)
    t = c + np.asarray(translate_px, dtype=np.float64) - A @ c
    return np.column_stack([A, t])


def random_affine(config: AugmentConfig, rng: np.random.Generator, size_wh: tuple[int, int]) -> np.ndarray:
    """A random 2x3 warp for an image of `size_wh` (width, height), drawn from the ranges of `config`."""
    W, H = size_wh
    t = config.translate_fraction
    return affine_matrix(
        size_wh,
        rotation_deg=rng.uniform(-config.rotation_deg, config.rotation_deg),
        scale=rng.uniform(*config.scale_range),
        shear_deg=(rng.uniform(-config.shear_deg, config.shear_deg), rng.uniform(-config.shear_deg, config.shear_deg)),
        translate_px=(rng.uniform(-t, t) * W, rng.uniform(-t, t) * H),
    )


def invert_affine(M: np.ndarray) -> np.ndarray:
    """The 2x3 warp undoing `M`."""
    A_inv = np.linalg.inv(M[:, :2])
    return np.column_stack([A_inv, -A_inv @ M[:, 2]])


def warp_points(uv: np.ndarray, M: np.ndarray, size_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pixels `uv` (N, 2) after the warp M: `(uv' (N, 2) float, inside (N,) bool)`.

    `inside` says the nearest pixel of uv' is in the output image of `size_wh` (width, height).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    u = M[0, 0] * uv[:, 0] + M[0, 1] * uv[:, 1] + M[0, 2]
    v = M[1, 0] * uv[:, 0] + M[1, 1] * uv[:, 1] + M[1, 2]
    warped = np.column_stack([u, v])
    W, H = size_wh
    r = np.rint(warped)
    inside = (r[:, 0] >= 0) & (r[:, 0] <= W - 1) & (r[:, 1] >= 0) & (r[:, 1] <= H - 1)
    return warped, inside


def warp_image(
    image: torch.Tensor,
    M: np.ndarray,
    interpolation: Interpolation = "bilinear",
    fill: float = 0.0,
) -> torch.Tensor:
    """`image` (C, H, W) of any dtype warped by M to the same size; pixels from outside it get `fill`.

    Use "nearest" for depth, masks and labels (values are copied, never mixed). Integer images come back in
    their dtype (bilinear results rounded).
    """
    _, H, W = image.shape
    M_inv = invert_affine(M)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    src_u = M_inv[0, 0] * u + M_inv[0, 1] * v + M_inv[0, 2]
    src_v = M_inv[1, 0] * u + M_inv[1, 1] * v + M_inv[1, 2]
    # align_corners=True: normalized -1 and 1 are the centres of the first and last pixels, as in our convention.
    grid = torch.stack([2 * src_u / max(W - 1, 1) - 1, 2 * src_v / max(H - 1, 1) - 1], dim=-1)  # (H, W, 2)
    values = image.to(torch.float64 if image.dtype in (torch.int32, torch.int64, torch.float64) else torch.float32)
    inside = (src_u > -0.5) & (src_u < W - 0.5) & (src_v > -0.5) & (src_v < H - 0.5)
    # Sampling picks the rounded source pixel for "nearest"; "border" padding then never reads outside, and
    # pixels whose source is outside the image are filled explicitly.
    out = F.grid_sample(
        values[None], grid[None].to(values.dtype), mode=interpolation, padding_mode="border", align_corners=True
    )[0]
    out = torch.where(inside[None], out, torch.as_tensor(fill, dtype=out.dtype))
    if image.dtype == torch.bool:
        return out > 0.5
    if not image.dtype.is_floating_point:
        return out.round().to(image.dtype)
    return out.to(image.dtype)


def warp_matches(
    matches: Matches,
    M_a: np.ndarray,
    M_b: np.ndarray,
    size_a_wh: tuple[int, int],
    size_b_wh: tuple[int, int],
) -> Matches:
    """`matches` between views A and B after warping A by `M_a` and B by `M_b`: nearest pixels, kept where both
    stay inside their images (sizes as (width, height))."""
    uv_a, inside_a = warp_points(matches.uv_a, M_a, size_a_wh)
    uv_b, inside_b = warp_points(matches.uv_b, M_b, size_b_wh)
    keep = inside_a & inside_b
    p_W = None if matches.p_W is None else matches.p_W[keep]
    return Matches(
        uv_a=np.rint(uv_a[keep]).astype(np.int64),
        uv_b=np.rint(uv_b[keep]).astype(np.int64),
        p_W=p_W,
    )
