"""How well a descriptor set's keypoints follow the object, measured with the simulator's ground truth.

Each descriptor d_i was sampled at a pixel of a reference frame. Back-projected through that frame's depth and
expressed in the object's frame, the pixel is a point on the object; projected with the object's pose at any other
frame it gives where keypoint i should be. The tracking error is the pixel distance between that and the spatial
expectation of the correspondence kernel; for DD-3D keypoints it is the distance in metres between the expected
back-projected point and the object point itself. It says, before any policy is trained, whether DD keypoints can
resolve the object as finely as the task needs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ml.policies.keypoints import (
    rescale_intrinsics,
    resize_depth_nearest,
    spatial_expectation_2d,
    spatial_expectation_3d,
)
from sim.episode_reader import EpisodeReader
from sim.object_points import project


def map_to_image(uv: np.ndarray, map_hw: tuple[int, int], image_hw: tuple[int, int]) -> np.ndarray:
    """Pixel coordinates (..., 2) on an (h, w) map -> pixel coordinates of an (H, W) image (centres aligned)."""
    scale = np.array([image_hw[1] / map_hw[1], image_hw[0] / map_hw[0]])
    return (np.asarray(uv, np.float64) + 0.5) * scale - 0.5


@dataclass
class ReferencePoints:
    """The object points under a descriptor set's reference pixels, in the object frame."""

    points_O: np.ndarray  # (P, 3)
    camera: str
    image_hw: tuple[int, int]  # the recorded image's size, in which the errors are measured


def reference_points(path: Path, camera: str, uv_image: np.ndarray, frame: int = 0) -> ReferencePoints:
    """Object-frame points of pixels `uv_image` (P, 2; recorded image pixels) of `frame` of episode `path`."""
    reader = EpisodeReader(path)
    depth_key = f"cameras/{camera}/depth_mm"
    depth = reader.frame(frame, [depth_key])[depth_key].astype(np.float64) / 1000.0
    geometry = reader.camera_geometry(camera, frame)
    px = np.clip(np.round(uv_image).astype(int), 0, [depth.shape[1] - 1, depth.shape[0] - 1])
    z = depth[px[:, 1], px[:, 0]]
    K = geometry.K
    p_C = np.stack([(uv_image[:, 0] - K[0, 2]) * z / K[0, 0], (uv_image[:, 1] - K[1, 2]) * z / K[1, 1], z], 1)
    p_W = (geometry.X_WC @ np.c_[p_C, np.ones(len(p_C))].T).T
    X_WO = reader.array("ground_truth/X_WO")[frame].astype(np.float64)
    image_hw = (int(depth.shape[0]), int(depth.shape[1]))
    return ReferencePoints(points_O=(np.linalg.inv(X_WO) @ p_W.T).T[:, :3], camera=camera, image_hw=image_hw)


def tracking_errors_px(
    path: Path,
    des: np.ndarray,
    descriptors: torch.Tensor,
    eta: float,
    reference: ReferencePoints,
    excluded: np.ndarray | None = None,
) -> np.ndarray:
    """(T, P) distances in recorded image pixels between each DD keypoint and where its object point is.

    `excluded` (T, h, w) bool: cells of `des` left out of the softmax (the robot's).
    """
    reader = EpisodeReader(path)
    X_WO = reader.array("ground_truth/X_WO").astype(np.float64)
    left_out = None if excluded is None else torch.from_numpy(np.asarray(excluded, bool))
    with torch.no_grad():
        des_t = torch.from_numpy(np.asarray(des, np.float32))
        keypoints = spatial_expectation_2d(des_t, descriptors.float(), eta, left_out)
    keypoints_px = map_to_image(keypoints.numpy(), (int(des.shape[-2]), int(des.shape[-1])), reference.image_hw)
    errors = np.empty(keypoints_px.shape[:2])
    for t in range(len(des)):
        geometry = reader.camera_geometry(reference.camera, t)
        points_W = (X_WO[t] @ np.c_[reference.points_O, np.ones(len(reference.points_O))].T).T[:, :3]
        errors[t] = np.linalg.norm(keypoints_px[t] - project(points_W, geometry.K, geometry.X_WC), axis=1)
    return errors


def tracking_errors_m(
    path: Path,
    des: np.ndarray,
    descriptors: torch.Tensor,
    eta: float,
    reference: ReferencePoints,
    excluded: np.ndarray | None = None,
) -> np.ndarray:
    """(T, P) distances in metres between each DD-3D keypoint (through the recorded depth at the cells of `des`)
    and its object point in the world. `excluded` as in `tracking_errors_px`."""
    reader = EpisodeReader(path)
    X_WO = reader.array("ground_truth/X_WO").astype(np.float64)
    depth = torch.from_numpy(reader.array(f"cameras/{reference.camera}/depth_mm").astype(np.float32) / 1000.0)
    hw = (int(des.shape[-2]), int(des.shape[-1]))
    geometries = [reader.camera_geometry(reference.camera, t) for t in range(len(des))]
    K = rescale_intrinsics(torch.from_numpy(np.stack([g.K for g in geometries])).float(), reference.image_hw, hw)
    X_WC = torch.from_numpy(np.stack([g.X_WC for g in geometries])).float()
    left_out = None if excluded is None else torch.from_numpy(np.asarray(excluded, bool))
    with torch.no_grad():
        des_t = torch.from_numpy(np.asarray(des, np.float32))
        depth_cells = resize_depth_nearest(depth, hw)
        keypoints_W = spatial_expectation_3d(des_t, descriptors.float(), eta, depth_cells, K, X_WC, left_out).numpy()
    points_O = np.c_[reference.points_O, np.ones(len(reference.points_O))]
    points_W = np.einsum("tij,pj->tpi", X_WO, points_O)[..., :3]
    return np.asarray(np.linalg.norm(keypoints_W - points_W, axis=-1))


def tracking_summary_3d(errors_m: Sequence[np.ndarray]) -> dict[str, float]:
    """Median and 90th percentile of 3D tracking errors, in millimetres."""
    flat = np.concatenate([np.asarray(e).reshape(-1) for e in errors_m]) * 1000.0
    return {
        "median_mm": float(np.median(flat)),
        "p90_mm": float(np.percentile(flat, 90)),
        "keypoints_measured": float(flat.size),
    }


def tracking_summary(errors: Sequence[np.ndarray], image_width: int) -> dict[str, float]:
    """Median and 90th percentile of the errors (pixels and fraction of the image width)."""
    flat = np.concatenate([np.asarray(e).reshape(-1) for e in errors])
    median, p90 = float(np.median(flat)), float(np.percentile(flat, 90))
    return {
        "median_px": median,
        "p90_px": p90,
        "median_over_width": median / image_width,
        "keypoints_measured": float(flat.size),
    }
