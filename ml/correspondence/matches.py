"""Pixel correspondences between two RGB-D views from depth and camera poses alone (the training signal of DON).

A pixel u_a of view A with a depth reading is back-projected to a world point, projected into view B and kept
if B sees that same point: it lands inside B, in front of the camera, on a pixel with a depth reading, and B's
depth there is not smaller than the predicted depth by more than a margin (otherwise something in front of the
point hides it in B). Pixels are (u, v) = (column, row); integer coordinates are pixel centres, as in Drake's
intrinsics (cx = (W - 1) / 2). Depth images are uint16 millimetres with 0 = no reading; depth is along the
camera's +z axis (Drake's camera frame: +x right, +y down, +z forward).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

MM_PER_M = 1000.0
MIN_DEPTH_M = 1e-6  # a projected point closer than this to the camera plane counts as behind it
# Photometric rejection: the mean |RGB difference| (0..255) a match may have. Rendered true matches differ little
# on evenly coloured surfaces (the table: < 5) but much on the box's fine texture, where a pixel's colour changes
# within a pixel's width (160 x 120: median 22, 80% below 50; 640 x 480: median 6, 91% below 50).
DEFAULT_MAX_RGB_DIFF = 50.0


@dataclass(frozen=True)
class Matches:
    """Corresponding pixels of two views, row i of `uv_a` matching row i of `uv_b`."""

    uv_a: np.ndarray  # (M, 2) int64 (u, v) in view A
    uv_b: np.ndarray  # (M, 2) int64 (u, v) in view B
    p_W: np.ndarray | None = None  # (M, 3) the world point both pixels see

    def __len__(self) -> int:
        return int(self.uv_a.shape[0])

    def subset(self, keep: np.ndarray) -> Matches:
        """The matches selected by a boolean mask or an index array `keep`."""
        p_W = None if self.p_W is None else self.p_W[keep]
        return Matches(uv_a=self.uv_a[keep], uv_b=self.uv_b[keep], p_W=p_W)


def depth_at(depth_mm: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Depth in metres of the integer pixels `uv` (N, 2) of a uint16 millimetre image; 0 where there is none."""
    uv = np.asarray(uv, dtype=np.int64)
    return depth_mm[uv[:, 1], uv[:, 0]].astype(np.float64) / MM_PER_M


def transform_points(X_AB: np.ndarray, p_B: np.ndarray) -> np.ndarray:
    """Points `p_B` (..., 3) expressed in frame B mapped to frame A by the 4x4 pose X_AB: (..., 3)."""
    p_B = np.asarray(p_B, dtype=np.float64)
    return np.stack(_transform(X_AB, p_B[..., 0], p_B[..., 1], p_B[..., 2]), axis=-1)


def backproject(depth_mm: np.ndarray, K: np.ndarray, X_WC: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points seen by the integer pixels `uv` (N, 2): `(p_W (N, 3), valid (N,))`, valid where depth > 0.

    Points of pixels without depth are returned at the camera centre; mask them with `valid`.
    """
    uv = np.asarray(uv, dtype=np.int64).reshape(-1, 2)
    z = depth_at(depth_mm, uv)  # (N,)
    p_C = _rays(K, uv[:, 0], uv[:, 1], z)
    return np.stack(_transform(X_WC, *p_C), axis=1), z > 0


def backproject_image(depth_mm: np.ndarray, K: np.ndarray, X_WC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World point of every pixel: `(p_W (H, W, 3), valid (H, W))`.

    The rays of a camera are kept between calls (a fixed camera, frame after frame, in the loop)."""
    K, X_WC = np.asarray(K, dtype=np.float64), np.asarray(X_WC, dtype=np.float64)
    H, W = depth_mm.shape
    rays_W = _world_rays(K.tobytes(), X_WC.tobytes(), H, W)  # (H, W, 3): p_W = t + z * ray
    z = depth_mm.astype(np.float64) / MM_PER_M
    return X_WC[:3, 3] + z[..., None] * rays_W, depth_mm > 0


@functools.lru_cache(maxsize=8)
def _world_rays(K_bytes: bytes, X_WC_bytes: bytes, height: int, width: int) -> np.ndarray:
    K = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3)
    X_WC = np.frombuffer(X_WC_bytes, dtype=np.float64).reshape(4, 4)
    uv = all_pixels(height, width)
    p_C = np.stack(_rays(K, uv[:, 0], uv[:, 1], np.ones(len(uv))), axis=1)
    rays = p_C @ X_WC[:3, :3].T
    rays.setflags(write=False)
    return rays.reshape(height, width, 3)


def project(p_W: np.ndarray, K: np.ndarray, X_WC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates of world points `p_W` (N, 3): `(uv (N, 2) float, z_C (N,))`, z_C their depth in C.

    Points with z_C <= 0 are behind the camera; their uv is meaningless.
    """
    p_W = np.asarray(p_W, dtype=np.float64).reshape(-1, 3)
    x, y, z = _transform(np.linalg.inv(X_WC), p_W[:, 0], p_W[:, 1], p_W[:, 2])
    u, v = _pixels(K, x, y, z)
    return np.stack([u, v], axis=1), z


def find_correspondences(
    depth_a: np.ndarray,
    K_a: np.ndarray,
    X_WC_a: np.ndarray,
    depth_b: np.ndarray,
    K_b: np.ndarray,
    X_WC_b: np.ndarray,
    uv_a: np.ndarray,
    occlusion_margin_m: float = 0.003,
    surface_tolerance_px: float | None = 2.0,
) -> Matches:
    """Matches in view B of the pixels `uv_a` (N, 2) of view A, pruned where B cannot see the same point.

    Pruned: no depth in A; projection outside B or behind B's camera; no depth in B at the projected pixel; or
    occluded in B, i.e. B's depth at the projection is smaller than the point's predicted depth by more than
    `occlusion_margin_m` (3 mm as in PDC). B's depth for that test is bilinearly interpolated at the sub-pixel
    projection (over neighbours with a reading), so that rounding to a pixel centre on a slanted surface does
    not look like an occlusion; the returned `uv_b` is the nearest pixel.

    With `surface_tolerance_px`, the nearest pixel must also see the point itself: its own back-projected point
    lies within `occlusion_margin_m` plus that many pixel footprints (depth / focal length in B) of it. Without
    this, a point on an object's silhouette whose projection rounds onto the background behind the object
    would pass the one-sided occlusion test and match the background.
    """
    H_b, W_b = depth_b.shape
    uv_a = np.asarray(uv_a, dtype=np.int64).reshape(-1, 2)
    z_a = depth_at(depth_a, uv_a)
    idx = np.flatnonzero(z_a > 0)  # rows of uv_a still in the running; every step below shrinks it
    # Straight from A's pixels into B's camera frame, on 1-D coordinate arrays: numpy's (N, 3) @ (3, 3) matmul
    # is several times slower than this for tall N.
    x, y, z = _transform(np.linalg.inv(X_WC_b) @ X_WC_a, *_rays(K_a, uv_a[idx, 0], uv_a[idx, 1], z_a[idx]))
    front = z > MIN_DEPTH_M
    idx, x, y, z = idx[front], x[front], y[front], z[front]
    u_f, v_f = _pixels(K_b, x, y, z)
    u_b, v_b = np.rint(u_f).astype(np.int64), np.rint(v_f).astype(np.int64)
    inside = (u_b >= 0) & (u_b < W_b) & (v_b >= 0) & (v_b < H_b)
    idx, x, y, z, u_f, v_f, u_b, v_b = (a[inside] for a in (idx, x, y, z, u_f, v_f, u_b, v_b))
    z_b = depth_b[v_b, u_b].astype(np.float64) / MM_PER_M
    seen = z_b > 0
    seen[seen] = _bilinear_depth_m(depth_b, u_f[seen], v_f[seen]) >= z[seen] - occlusion_margin_m
    if surface_tolerance_px is not None:
        s = np.flatnonzero(seen)
        qx, qy, qz = _rays(K_b, u_b[s], v_b[s], z_b[s])  # what B's nearest pixel sees, in B's frame
        gap_m = np.sqrt((qx - x[s]) ** 2 + (qy - y[s]) ** 2 + (qz - z[s]) ** 2)
        seen[s] = gap_m <= occlusion_margin_m + surface_tolerance_px * z_b[s] / float(K_b[0, 0])
    idx, x, y, z, u_b, v_b = (a[seen] for a in (idx, x, y, z, u_b, v_b))
    p_W = np.stack(_transform(X_WC_b, x, y, z), axis=1)
    return Matches(uv_a=uv_a[idx], uv_b=np.stack([u_b, v_b], axis=1), p_W=p_W)


Components = tuple[np.ndarray, np.ndarray, np.ndarray]


def _rays(K: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> Components:
    """Camera-frame points at depth `z` on the rays through pixels (u, v)."""
    K_inv = np.linalg.inv(K)
    u, v = u.astype(np.float64), v.astype(np.float64)
    x = (K_inv[0, 0] * u + K_inv[0, 1] * v + K_inv[0, 2]) * z
    y = (K_inv[1, 0] * u + K_inv[1, 1] * v + K_inv[1, 2]) * z
    z_C = (K_inv[2, 0] * u + K_inv[2, 1] * v + K_inv[2, 2]) * z
    return x, y, z_C


def _transform(X: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> Components:
    """Points (x, y, z) mapped by the 4x4 rigid transform X."""
    R, t = X[:3, :3], X[:3, 3]
    return (
        R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0],
        R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1],
        R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2],
    )


def _pixels(K: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel (u, v) of camera-frame points; z is clamped away from 0 (callers mask z <= 0 themselves)."""
    z = np.where(np.abs(z) > MIN_DEPTH_M, z, MIN_DEPTH_M)
    w = K[2, 0] * x + K[2, 1] * y + K[2, 2] * z
    return (K[0, 0] * x + K[0, 1] * y + K[0, 2] * z) / w, (K[1, 0] * x + K[1, 1] * y + K[1, 2] * z) / w


def _bilinear_depth_m(depth_mm: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Depth in metres at sub-pixel points (u, v), interpolated over the neighbours that have a reading."""
    H, W = depth_mm.shape
    u0 = np.clip(np.floor(u).astype(np.int64), 0, W - 1)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, H - 1)
    u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
    fu, fv = np.clip(u - u0, 0.0, 1.0), np.clip(v - v0, 0.0, 1.0)
    total = np.zeros(len(u))
    weighted = np.zeros(len(u))
    for uu, vv, weight in (
        (u0, v0, (1 - fu) * (1 - fv)),
        (u1, v0, fu * (1 - fv)),
        (u0, v1, (1 - fu) * fv),
        (u1, v1, fu * fv),
    ):
        d = depth_mm[vv, uu].astype(np.float64)
        weight = weight * (d > 0)
        total += weight
        weighted += weight * d
    # Callers only ask where the nearest pixel has a reading, so some weight is always positive.
    return weighted / np.maximum(total, 1e-12) / MM_PER_M


def sample_pixels(mask: np.ndarray, count: int, rng: np.random.Generator, replace: bool = False) -> np.ndarray:
    """`count` random pixels (u, v) where `mask` (H, W) is true: (count, 2) int64.

    Without `replace`, pixels are distinct and fewer than `count` come back when the mask has fewer pixels.
    """
    v, u = np.nonzero(mask)
    if len(u) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if replace:
        chosen = rng.integers(0, len(u), size=count)
    else:
        chosen = rng.choice(len(u), size=min(count, len(u)), replace=False)
    return np.column_stack([u[chosen], v[chosen]]).astype(np.int64)


def all_pixels(height: int, width: int) -> np.ndarray:
    """Every pixel (u, v) of a `height` x `width` image, row by row: (H * W, 2) int64."""
    v, u = np.mgrid[0:height, 0:width]
    return np.column_stack([u.ravel(), v.ravel()]).astype(np.int64)


def photometric_consistent(
    rgb_a: np.ndarray,
    rgb_b: np.ndarray,
    uv_a: np.ndarray,
    uv_b: np.ndarray,
    max_diff: float = DEFAULT_MAX_RGB_DIFF,
) -> np.ndarray:
    """Which matches have similar colours in both views: (M,) bool, mean |RGB difference| <= `max_diff`.

    Images are (H, W, 3) uint8; `max_diff` is in 0..255 units, averaged over the three channels.
    """
    colour_a = rgb_a[uv_a[:, 1], uv_a[:, 0]].astype(np.float32)
    colour_b = rgb_b[uv_b[:, 1], uv_b[:, 0]].astype(np.float32)
    return np.abs(colour_a - colour_b).mean(axis=1) <= max_diff
