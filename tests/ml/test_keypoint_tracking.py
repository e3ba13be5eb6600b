"""The tracking error of descriptor keypoints against the simulator's ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ml.policies.keypoint_tracking import (
    map_to_image,
    reference_points,
    tracking_errors_m,
    tracking_errors_px,
    tracking_summary,
    tracking_summary_3d,
)
from sim.episode_reader import EpisodeReader

CAMERA = "left"


def _oracle_descriptors(path: Path) -> np.ndarray:
    """Perfect descriptors: each object pixel's coordinates in the object frame; everything else far away."""
    reader = EpisodeReader(path)
    depth = reader.array(f"cameras/{CAMERA}/depth_mm").astype(np.float64) / 1000.0
    label = reader.array(f"ground_truth/cameras/{CAMERA}/label")
    on_object = label == int(reader.attrs["labels"]["object"])
    X_WO = reader.array("ground_truth/X_WO").astype(np.float64)
    t_count, h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    des = np.full((t_count, 3, h, w), 10.0, np.float32)
    for t in range(t_count):
        geometry = reader.camera_geometry(CAMERA, t)
        K, z = geometry.K, depth[t]
        p_C = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z, np.ones_like(z)], -1)
        p_O = (np.linalg.inv(X_WO[t]) @ geometry.X_WC @ p_C.reshape(-1, 4).T).T[:, :3].reshape(h, w, 3)
        des[t][:, on_object[t]] = p_O[on_object[t]].T
    return des


def test_map_to_image_aligns_pixel_centres() -> None:
    np.testing.assert_allclose(
        map_to_image(np.array([[0.0, 0.0], [19.0, 14.0]]), (15, 20), (120, 160)), [[3.5, 3.5], [155.5, 115.5]]
    )


def test_perfect_descriptors_track_the_object_across_episodes(reach_episodes: list[Path]) -> None:
    ref_path, other_path = reach_episodes[:2]
    ref_des = _oracle_descriptors(ref_path)
    reader = EpisodeReader(ref_path)
    on_object = reader.frame(0, [f"ground_truth/cameras/{CAMERA}/label"])[f"ground_truth/cameras/{CAMERA}/label"]
    on_object = on_object == int(reader.attrs["labels"]["object"])
    rows, cols = np.nonzero(on_object)
    pick = np.linspace(0, len(rows) - 1, 6).astype(int)
    uv = np.stack([cols[pick], rows[pick]], 1).astype(np.float64)
    descriptors = torch.from_numpy(ref_des[0][:, rows[pick], cols[pick]].T.copy())
    points = reference_points(ref_path, CAMERA, uv)

    errors = tracking_errors_px(other_path, _oracle_descriptors(other_path), descriptors, 1e-5, points)
    summary = tracking_summary([errors], 160)
    assert errors.shape[1] == 6
    assert summary["median_px"] < 1.0  # the other episode's box is elsewhere and turned: still found

    shuffled = descriptors[torch.tensor([1, 2, 3, 4, 5, 0])]  # wrong descriptors for the reference pixels
    wrong = tracking_summary(
        [tracking_errors_px(other_path, _oracle_descriptors(other_path), shuffled, 1e-5, points)], 160
    )
    assert wrong["median_px"] > 3 * max(summary["median_px"], 1.0)


def test_perfect_descriptors_give_3d_keypoints_on_the_object_and_wrong_ones_do_not(reach_episodes: list[Path]) -> None:
    ref_path, other_path = reach_episodes[:2]
    ref_des = _oracle_descriptors(ref_path)
    reader = EpisodeReader(ref_path)
    label = reader.frame(0, [f"ground_truth/cameras/{CAMERA}/label"])[f"ground_truth/cameras/{CAMERA}/label"]
    rows, cols = np.nonzero(label == int(reader.attrs["labels"]["object"]))
    pick = np.linspace(0, len(rows) - 1, 6).astype(int)
    descriptors = torch.from_numpy(ref_des[0][:, rows[pick], cols[pick]].T.copy())
    points = reference_points(ref_path, CAMERA, np.stack([cols[pick], rows[pick]], 1).astype(np.float64))
    other = _oracle_descriptors(other_path)

    right = tracking_summary_3d([tracking_errors_m(other_path, other, descriptors, 1e-5, points)])
    assert right["median_mm"] < 3.0 and right["keypoints_measured"] == 6 * len(other)
    shuffled = descriptors[torch.tensor([1, 2, 3, 4, 5, 0])]
    wrong = tracking_summary_3d([tracking_errors_m(other_path, other, shuffled, 1e-5, points)])
    assert wrong["median_mm"] > 10.0  # other points of the box: centimetres away
