"""Hand poses that show the board to one camera: spread in distance, image position and tilt, inside the image.

They are drawn around where the camera is believed to be (the scenario's `eye_W` / `target_W`, which on a real
rig is a tape-measure guess): the calibration only needs the board in view, not this guess to be right. Whether the
arm can reach a pose is the pose source's business (an IK solve); it skips the ones it cannot.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from sim.calibration.board import BOARD, X_GB, BoardSpec
from sim.calibration.hand_eye import CalibrationError, inverse

GRASP_IN_BODY_Z_M = 0.113  # wsg50.sdf's `grasp` frame E on the gripper's body
MAX_MISSES = 10_000  # samples in a row that fit nowhere: the camera cannot see the workspace


def board_in_hand_design() -> np.ndarray:
    """X_EB as the mount is designed (board.py's X_GB seen from the grasp frame); the calibration estimates it."""
    X_GE = np.eye(4)
    X_GE[2, 3] = GRASP_IN_BODY_Z_M
    return inverse(X_GE) @ X_GB.GetAsMatrix4()


@dataclass(frozen=True)
class PoseSpread:
    """How far the views range: board distance from the camera, tilt away from facing it, roll about its normal."""

    distance_m: tuple[float, float] = (0.38, 0.55)
    max_tilt_deg: float = 30.0
    max_roll_deg: float = 25.0
    image_fraction: float = 0.5  # the board's centre falls in this central fraction of the image's width and height
    edge_px: float = 12.0  # every outer corner of the pattern at least this far inside the image
    min_hand_height_m: float = 0.12  # keeps the board's lower edge off the table


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K


def _facing(direction_C: np.ndarray, down_C: np.ndarray) -> np.ndarray:
    """R_CB of a board whose z (into the plate) runs along `direction_C` and rows (y) as far down as it can."""
    z = direction_C / np.linalg.norm(direction_C)
    y = down_C - (down_C @ z) * z
    y /= np.linalg.norm(y)
    return np.column_stack([np.cross(y, z), y, z])


def _sample_board_in_camera(
    rng: np.random.Generator, K: np.ndarray, size_px: tuple[int, int], down_C: np.ndarray, spread: PoseSpread
) -> np.ndarray:
    """One X_CB: the board's centre at a random depth and pixel, facing the camera, then tilted and rolled."""
    w, h = size_px
    u = w / 2 + rng.uniform(-0.5, 0.5) * spread.image_fraction * w
    v = h / 2 + rng.uniform(-0.5, 0.5) * spread.image_fraction * h
    ray = np.linalg.solve(K, np.array([u, v, 1.0]))
    centre_C = ray * rng.uniform(*spread.distance_m)
    R_CB = _facing(centre_C, down_C)
    tilt_axis = R_CB @ np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a), 0.0])
    R_CB = _rotation(tilt_axis, np.deg2rad(spread.max_tilt_deg) * np.sqrt(rng.uniform())) @ R_CB
    R_CB = R_CB @ _rotation(np.array([0.0, 0.0, 1.0]), np.deg2rad(rng.uniform(-1, 1) * spread.max_roll_deg))
    X_CB = np.eye(4)
    X_CB[:3, :3] = R_CB
    centre_B = np.array([*BOARD.size_m, 0.0]) / 2.0
    X_CB[:3, 3] = centre_C - R_CB @ centre_B
    return X_CB


def _inside_image(X_CB: np.ndarray, K: np.ndarray, size_px: tuple[int, int], edge_px: float, board: BoardSpec) -> bool:
    w_m, h_m = board.size_m
    outline_B = np.array([[0.0, 0.0, 0.0], [w_m, 0.0, 0.0], [w_m, h_m, 0.0], [0.0, h_m, 0.0]])
    p_C = outline_B @ X_CB[:3, :3].T + X_CB[:3, 3]
    if np.any(p_C[:, 2] <= 0.05):
        return False
    uv = (p_C @ K.T)[:, :2] / p_C[:, 2:3]
    w, h = size_px
    return bool(np.all((uv >= edge_px) & (uv <= np.array([w - 1 - edge_px, h - 1 - edge_px]))))


def hand_pose_candidates(
    X_WC_guess: np.ndarray,
    K: np.ndarray,
    size_px: tuple[int, int],
    workspace_W: tuple[np.ndarray, np.ndarray],
    seed: int = 0,
    spread: PoseSpread = PoseSpread(),
    X_EB: np.ndarray | None = None,
    board: BoardSpec = BOARD,
) -> Iterator[np.ndarray]:
    """Endless hand poses X_WE (4x4) that put the whole board in the camera's image, the hand inside the
    workspace box (lower, upper corners) and above `spread.min_hand_height_m`."""
    rng = np.random.default_rng(seed)
    X_EB = board_in_hand_design() if X_EB is None else X_EB
    X_BE = inverse(X_EB)
    down_C = X_WC_guess[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    low, high = (np.asarray(c, float) for c in workspace_W)
    misses = 0
    while misses < MAX_MISSES:
        X_CB = _sample_board_in_camera(rng, K, size_px, down_C, spread)
        X_WE = X_WC_guess @ X_CB @ X_BE
        p = X_WE[:3, 3]
        fits = np.all(p >= low) and np.all(p <= high) and p[2] >= spread.min_hand_height_m
        if not fits or not _inside_image(X_CB, K, size_px, spread.edge_px, board):
            misses += 1
            continue
        misses = 0
        yield X_WE
    raise CalibrationError(
        f"no hand pose in {MAX_MISSES} tries puts the board in view with the hand inside the workspace: "
        "is the camera looking at the workspace?"
    )
