"""The board in an image: its chessboard corners (OpenCV's ChArUco detector) and its pose in the camera (PnP)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sim.calibration.board import BOARD, BoardSpec

MIN_CORNERS = 6  # fewer corners than this give a pose too poorly constrained to calibrate with


@dataclass(frozen=True)
class BoardView:
    """The corners of the board found in one image: their ids (`BoardSpec.corners_B`) and pixels (u, v)."""

    ids: np.ndarray  # (N,) int
    uv: np.ndarray  # (N, 2) float, pixel centres at integers


class BoardDetector:
    """Finds the board's corners in images (the OpenCV detector is built once)."""

    def __init__(self, board: BoardSpec = BOARD, min_corners: int = MIN_CORNERS) -> None:
        self.board = board
        self.min_corners = min_corners
        self._detector = cv2.aruco.CharucoDetector(board.cv_board())

    def detect(self, image: np.ndarray) -> BoardView | None:
        """The board's corners in `image` (H, W, 3) RGB or (H, W) grey; None when fewer than `min_corners`."""
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        corners, ids, _, _ = self._detector.detectBoard(np.ascontiguousarray(grey, dtype=np.uint8))
        if ids is None or len(ids) < self.min_corners:
            return None
        return BoardView(ids=np.asarray(ids, int).reshape(-1), uv=np.asarray(corners, float).reshape(-1, 2))


def to_rvec_tvec(X_CB: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's rotation vector and translation of a 4x4 pose."""
    rvec, _ = cv2.Rodrigues(np.asarray(X_CB[:3, :3], float))
    return rvec.reshape(3), np.asarray(X_CB[:3, 3], float).copy()


def from_rvec_tvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """The 4x4 pose of an OpenCV rotation vector and translation."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))
    X = np.eye(4)
    X[:3, :3] = R
    X[:3, 3] = np.asarray(tvec, float).reshape(3)
    return X


def project_points(points_C: np.ndarray, K: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """Pixels (u, v) of points given in the camera frame, through K and OpenCV's distortion model.  # (N, 2)"""
    uv, _ = cv2.projectPoints(
        np.asarray(points_C, float).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.asarray(K, float), distortion
    )
    return np.asarray(uv, float).reshape(-1, 2)


def board_pose(view: BoardView, K: np.ndarray, distortion: np.ndarray, board: BoardSpec = BOARD) -> np.ndarray:
    """X_CB, the board in the camera, from one view: planar PnP (IPPE), then Levenberg-Marquardt on all corners."""
    p_B = board.corners_B(view.ids)
    uv = view.uv.reshape(-1, 1, 2)
    K = np.asarray(K, float)
    dist = np.asarray(distortion, float)
    ok, rvec, tvec = cv2.solvePnP(p_B, uv, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError(f"no board pose fits the {len(view.ids)} corners")
    rvec, tvec = cv2.solvePnPRefineLM(p_B, uv, K, dist, rvec, tvec)
    return from_rvec_tvec(rvec, tvec)
