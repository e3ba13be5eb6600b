"""Object masks from depth alone, scored against the simulator's label images."""

from __future__ import annotations

import numpy as np
import pytest

from ml.correspondence.masks import (
    MaskConfig,
    connected_components,
    hand_points,
    keep_large_components,
    mask_iou,
    object_mask,
    opening,
)
from ml.correspondence.matches import backproject_image
from sim.episode_reader import EpisodeReader
from tests.ml.conftest import CLOSE_FRAMES, HIGH_FRAMES

FRAMES = (*HIGH_FRAMES, 5, 6, *CLOSE_FRAMES)


def frame_views(reader: EpisodeReader, index: int, camera: str) -> dict[str, np.ndarray]:
    f = reader.frame(index)
    labels = f[f"ground_truth/cameras/{camera}/label"]
    return {
        "depth_mm": f[f"cameras/{camera}/depth_mm"],
        "K": f[f"cameras/{camera}/K"],
        "X_WC": f[f"cameras/{camera}/X_WC"],
        "X_WE": f["X_WE"],
        "width": f["gripper_width_m"],
        "object": labels == reader.attrs["labels"]["object"],
        "robot": np.isin(labels, reader.attrs["labels"]["robot"]),
    }


def test_masks_match_the_object_labels(reach_readers: list[EpisodeReader]) -> None:
    ious = {}
    for e, reader in enumerate(reach_readers):
        for t in FRAMES:
            for camera in ("left", "right"):
                v = frame_views(reader, t, camera)
                mask = object_mask(v["depth_mm"], v["K"], v["X_WC"], v["X_WE"])
                ious[(e, t, camera)] = mask_iou(mask, v["object"])
                assert not (mask & v["robot"]).any(), f"robot pixels in the mask at {(e, t, camera)}"
    values = np.array(list(ious.values()))
    worst = min(ious, key=ious.__getitem__)
    print(f"mask IoU mean {values.mean():.3f} min {values.min():.3f} at {worst} over {len(values)} views")
    assert values.mean() >= 0.9
    assert values.min() >= 0.85, f"IoU {values.min():.3f} at {worst}"


def test_the_hand_boxes_remove_the_gripper_hovering_over_the_box(reach_readers: list[EpisodeReader]) -> None:
    # Without the hand pose only the height limit removes the robot, and the fingers next to the box remain.
    v = frame_views(reach_readers[0], CLOSE_FRAMES[-1], "left")
    no_hand = object_mask(v["depth_mm"], v["K"], v["X_WC"], None)
    with_hand = object_mask(v["depth_mm"], v["K"], v["X_WC"], v["X_WE"])
    with_width = object_mask(v["depth_mm"], v["K"], v["X_WC"], v["X_WE"], gripper_width_m=float(v["width"]))
    assert (no_hand & v["robot"]).sum() > 20
    assert not (with_hand & v["robot"]).any()
    assert mask_iou(with_width, v["object"]) >= mask_iou(with_hand, v["object"]) - 1e-9
    # Every robot pixel in the box's neighbourhood below the height limit lies in the boxes of frame E.
    p_W, valid = backproject_image(v["depth_mm"], v["K"], v["X_WC"])
    low_robot = v["robot"] & valid & (p_W[..., 2] < MaskConfig().max_height_m) & (p_W[..., 0] > 0.25)
    assert low_robot.sum() > 20
    assert hand_points(p_W[low_robot], v["X_WE"], margin_m=0.005).all()


def test_opening_removes_specks_and_slivers_and_keeps_blobs() -> None:
    mask = np.zeros((30, 40), dtype=bool)
    mask[5:15, 5:20] = True  # a blob
    mask[20, 30] = True  # a speck
    mask[25:27, 2:30] = True  # a sliver 2 pixels wide: thinner than the 3 x 3 element
    mask[0:4, 36:40] = True  # a blob in the corner: the image border does not erode it
    expected = np.zeros_like(mask)
    expected[5:15, 5:20] = True
    expected[0:4, 36:40] = True
    np.testing.assert_array_equal(opening(mask, 1), expected)
    assert not opening(np.zeros((5, 5), dtype=bool)).any()


def test_connected_components_and_the_size_filter() -> None:
    mask = np.zeros((40, 50), dtype=bool)
    mask[2:12, 2:30] = True  # 280 pixels
    mask[20:35, 10] = True  # a line, 15 pixels
    mask[35, 11] = True  # touches the line diagonally: same component (8-connected)
    mask[30:34, 20:24] = True  # 16 pixels
    mask[12:30, 40] = True  # a U-shape: left arm...
    mask[12:30, 45] = True  # ...right arm...
    mask[12, 40:46] = True  # ...joined at the top: one component with a long geodesic path
    labels = connected_components(mask)
    assert (labels[~mask] == 0).all() and (labels[mask] > 0).all()
    ids = {int(labels[3, 3]), int(labels[25, 10]), int(labels[31, 21]), int(labels[29, 45])}
    assert len(ids) == 4
    assert labels[35, 11] == labels[20, 10] and labels[29, 40] == labels[29, 45] == labels[12, 43]
    sizes = {i: int((labels == i).sum()) for i in ids}
    assert sorted(sizes.values()) == [16, 16, 40, 280]
    kept = keep_large_components(mask, 0.1)  # 28 pixels and more
    np.testing.assert_array_equal(kept, mask & ~(labels == labels[25, 10]) & ~(labels == labels[31, 21]))


def test_mask_config_refuses_inconsistent_values() -> None:
    with pytest.raises(ValueError, match="max_height_m"):
        MaskConfig(min_height_m=0.2, max_height_m=0.1)
    with pytest.raises(ValueError, match="tip_margin_m"):
        MaskConfig(tip_margin_m=-0.001)
    with pytest.raises(ValueError, match="min_component_fraction"):
        MaskConfig(min_component_fraction=2.0)


def test_mask_iou() -> None:
    a = np.zeros((4, 4), dtype=bool)
    b = a.copy()
    assert mask_iou(a, b) == 1.0
    a[0, :2] = True
    b[0, 1:3] = True
    assert mask_iou(a, b) == pytest.approx(1 / 3)
