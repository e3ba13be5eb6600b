"""The robot's pixels and descriptor-map cells from depth and the hand pose, scored against the label images."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ml.correspondence.masks import robot_pixels
from ml.correspondence.robot_cells import episode_robot_cells, pixels_to_cells
from sim.episode_reader import EpisodeReader
from tests.ml.conftest import CLOSE_FRAMES, HIGH_FRAMES, record_blind_episode
from tests.ml.test_masks import frame_views


def test_robot_pixels_cover_the_hand_over_the_box_and_spare_the_box(reach_readers: list[EpisodeReader]) -> None:
    for reader in reach_readers:
        for t in (*HIGH_FRAMES, *CLOSE_FRAMES):
            for camera in ("left", "right"):
                v = frame_views(reader, t, camera)
                robot = robot_pixels(v["depth_mm"], v["K"], v["X_WC"], v["X_WE"], float(v["width"]))
                seen = v["robot"] & (v["depth_mm"] > 0)
                assert (robot & seen).sum() >= 0.95 * seen.sum(), f"robot pixels missed at {(t, camera)}"
                assert (robot & v["object"]).sum() <= 0.03 * v["object"].sum(), f"box pixels taken at {(t, camera)}"
                assert not (robot & ~v["robot"] & ~v["object"]).any(), f"table pixels taken at {(t, camera)}"


def test_a_cell_is_the_robots_when_the_robot_fills_most_of_it() -> None:
    pixels = np.zeros((1, 8, 8), dtype=bool)
    pixels[0, :4, :2] = True  # half of the top-left 4x4 cell
    pixels[0, 4:, 4:5] = True  # a quarter of the bottom-right cell
    np.testing.assert_array_equal(pixels_to_cells(pixels, (2, 2))[0], [[True, False], [False, False]])
    np.testing.assert_array_equal(pixels_to_cells(pixels, (8, 8)), pixels)


def test_episode_robot_cells_follow_the_hand_down_to_the_box(reach_episodes: list[Path]) -> None:
    reader = EpisodeReader(reach_episodes[0])
    cells = episode_robot_cells(reach_episodes[0], "left", (15, 20))  # the stride-8 map of 160 x 120 images
    assert cells.shape == (len(reader), 15, 20) and cells.dtype == bool
    labels = reader.array("ground_truth/cameras/left/label")
    box = pixels_to_cells(labels == reader.attrs["labels"]["object"], (15, 20))
    close = cells[list(CLOSE_FRAMES)]
    assert close.any(axis=(1, 2)).all()  # the hand is in view over the box
    assert not (close & box[list(CLOSE_FRAMES)]).any()  # the box's own cells stay in the softmax
    robot = pixels_to_cells(np.isin(labels, reader.attrs["labels"]["robot"]), (15, 20))
    print(f"robot cells {int(cells.sum())}, labelled robot {int(robot.sum())}, both {int((cells & robot).sum())}")
    assert (cells & robot).sum() >= 0.9 * robot.sum()
    assert (cells & ~robot).sum() <= 0.1 * cells.sum()


def test_an_episode_without_depth_images_is_refused_with_what_to_do(tmp_path: Path) -> None:
    blind = record_blind_episode(tmp_path / "blind.zarr", time_limit_s=0.3)
    with pytest.raises(ValueError, match=r"no depth images of camera 'left'.*exclude_robot=false"):
        episode_robot_cells(blind, "left", (15, 20))
