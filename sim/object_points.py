"""A fixed set of points on each object, in the object's frame: the ground truth of the GT-3D/GT-2D baselines."""

from __future__ import annotations

import numpy as np

from sim.objects import object_dimensions

POINTS_PER_OBJECT = 16


def object_points_O(object_name: str, count: int = POINTS_PER_OBJECT) -> np.ndarray:
    """`count` points on the visible (top and side) surfaces of the object, always the same ones. (count, 3)"""
    rng = np.random.default_rng(1234)
    dims = np.asarray(object_dimensions(object_name), float)
    if object_name == "plate":
        radius, height = dims[0] / 2.0, dims[2]
        r = radius * np.sqrt(rng.uniform(0.05, 0.9, count))
        theta = rng.uniform(0, 2 * np.pi, count)
        return np.column_stack([r * np.cos(theta), r * np.sin(theta), np.full(count, height / 2.0)])
    half = dims / 2.0
    top = count * 3 // 4
    points = np.column_stack([rng.uniform(-0.9, 0.9, (top, 2)) * half[:2], np.full(top, half[2])])
    sides = []
    for i in range(count - top):
        axis = i % 2
        p = rng.uniform(-0.9, 0.9, 3) * half
        p[axis] = half[axis] * (1 if (i // 2) % 2 == 0 else -1)
        sides.append(p)
    return np.vstack([points, np.array(sides).reshape(-1, 3)])


def project(points_W: np.ndarray, K: np.ndarray, X_WC: np.ndarray) -> np.ndarray:
    """Pixel coordinates (u, v) of world points in a camera with intrinsics K and pose X_WC. (N, 2)"""
    X_CW = np.linalg.inv(X_WC)
    p_C = (X_CW[:3, :3] @ points_W.T).T + X_CW[:3, 3]
    uvw = (K @ p_C.T).T
    return uvw[:, :2] / uvw[:, 2:3]
