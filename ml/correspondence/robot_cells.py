"""Which cells of a descriptor map see the robot, from the depth image and the hand pose alone (no labels).

Once the hand hovers over the object, some descriptors match the gripper better than the object and their
keypoints jump onto the robot (README, "Where dd_2d fails"). A robot knows where its hand is and a calibrated
depth camera where each pixel's surface is, so those cells can be left out of the correspondence softmax, in
training and in the loop alike.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ml.correspondence.masks import robot_pixels
from sim.episode_reader import EpisodeReader

# A cell is the robot's when at least this fraction of its pixels see the robot.
ROBOT_CELL_FRACTION = 0.5


def pixels_to_cells(pixels: np.ndarray, hw: tuple[int, int], fraction: float = ROBOT_CELL_FRACTION) -> np.ndarray:
    """(T, H, W) bool pixels -> (T, h, w) bool: the cells of an (h, w) map of the same view that they mostly fill."""
    t = torch.from_numpy(np.ascontiguousarray(pixels, dtype=np.float32))[:, None]
    share = F.interpolate(t, size=hw, mode="area") if t.shape[-2:] != hw else t
    return (share[:, 0] >= fraction).numpy()


def robot_cells(
    depth_mm: np.ndarray,
    K: np.ndarray,
    X_WC: np.ndarray,
    X_WE: np.ndarray,
    gripper_width_m: np.ndarray,
    hw: tuple[int, int],
) -> np.ndarray:
    """Robot cells (T, h, w) of frames with depth (T, H, W), intrinsics (T, 3, 3) and camera poses (T, 4, 4) (or
    one of each for a fixed camera), hand poses (T, 4, 4) and gripper widths (T,), on an (h, w) map."""
    T = len(depth_mm)
    K = np.broadcast_to(K, (T, 3, 3))
    X_WC = np.broadcast_to(X_WC, (T, 4, 4))
    pixels = np.stack([robot_pixels(depth_mm[t], K[t], X_WC[t], X_WE[t], float(gripper_width_m[t])) for t in range(T)])
    return pixels_to_cells(pixels, hw)


def episode_robot_cells(path: Path, camera: str, hw: tuple[int, int]) -> np.ndarray:
    """Robot cells (T, h, w) of every frame of a recorded episode, seen by `camera`, on an (h, w) map."""
    reader = EpisodeReader(path)
    if f"cameras/{camera}/depth_mm" not in set(reader.keys()):
        raise ValueError(
            f"episode {path} has no depth images of camera {camera!r}, which exclude_robot needs to find the "
            "robot's pixels: record with depth or set exclude_robot=false"
        )
    return robot_cells(
        reader.array(f"cameras/{camera}/depth_mm"),
        reader.array(f"cameras/{camera}/K").astype(np.float64),
        reader.array(f"cameras/{camera}/X_WC").astype(np.float64),
        reader.array("X_WE").astype(np.float64),
        reader.array("gripper_width_m").astype(np.float64).reshape(-1),
        hw,
    )
