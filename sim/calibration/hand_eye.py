"""Eye-to-hand calibration: a fixed camera C, a board B held by the hand E, hand poses X_WE from the arm.

Every view i satisfies X_WE_i X_EB = X_WC X_CB_i with two unknowns, the camera in the world X_WC and the board in
the hand X_EB. OpenCV's `calibrateHandEye` solves the eye-in-hand form X_bg_i X_gc X_ct_i = const; handing it the
inverted hand poses X_EW_i as "gripper to base" turns it into X_EW_i X_WC X_CB_i = X_EB (the eye-to-hand trick), so
its "camera to gripper" is X_WC. That closed-form start is then refined by least squares on the corners'
reprojection error in every view, which weighs each corner as the detector measured it (a PnP pose per view throws
that away: its depth is the noisiest direction and the closed form trusts it as much as the rest).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from sim.calibration.board import BOARD, BoardSpec
from sim.calibration.detection import BoardView, from_rvec_tvec, project_points

MIN_VIEWS = 3
MIN_ROTATION_SPREAD_DEG = 5.0  # hand orientations must differ about two axes by at least this


class CalibrationError(ValueError):
    """The views cannot determine the calibration (too few, or the hand never turned)."""


@dataclass(frozen=True)
class HandEyeView:
    """One view: where the arm says the hand was, the corners the camera saw and the board pose PnP gave."""

    X_WE: np.ndarray  # (4, 4)
    corners: BoardView
    X_CB: np.ndarray  # (4, 4)


@dataclass(frozen=True)
class HandEyeResult:
    """The camera in the world, the board in the hand, and the RMS reprojection error of the views they fit."""

    X_WC: np.ndarray  # (4, 4)
    X_EB: np.ndarray  # (4, 4)
    rms_px: float


def inverse(X: np.ndarray) -> np.ndarray:
    """The inverse of a 4x4 rigid transform."""
    R, p = X[:3, :3], X[:3, 3]
    X_inv = np.eye(4)
    X_inv[:3, :3] = R.T
    X_inv[:3, 3] = -R.T @ p
    return X_inv


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation matrix nearest a 3x3 matrix (chordal mean when `M` is a sum of rotations)."""
    U, _, Vt = np.linalg.svd(M)
    return np.asarray(U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt)


def check_rotation_spread(X_WE: Sequence[np.ndarray]) -> None:
    """Refuse hand poses whose orientations do not turn about two different axes (X_WC is then undetermined)."""
    if len(X_WE) < MIN_VIEWS:
        raise CalibrationError(f"eye-to-hand calibration needs at least {MIN_VIEWS} views, got {len(X_WE)}")
    R0 = X_WE[0][:3, :3]
    turns = np.array([cv2.Rodrigues(R0.T @ X[:3, :3])[0].reshape(3) for X in X_WE])  # (N, 3) axis * angle
    spread = np.linalg.svd(turns, compute_uv=False)
    second_deg = np.rad2deg(spread[1] / np.sqrt(len(X_WE))) if len(spread) > 1 else 0.0
    if second_deg < MIN_ROTATION_SPREAD_DEG:
        raise CalibrationError(
            f"the hand must turn about two axes by at least {MIN_ROTATION_SPREAD_DEG} degrees between views "
            f"(second rotation spread {second_deg:.2f} degrees)"
        )


def initial_eye_to_hand(views: Sequence[HandEyeView]) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form X_WC (OpenCV's Park-Martin hand-eye on inverted hand poses) and the mean X_EB it implies."""
    X_EW = [inverse(v.X_WE) for v in views]
    R_WC, p_WC = cv2.calibrateHandEye(
        [X[:3, :3] for X in X_EW],
        [X[:3, 3].reshape(3, 1) for X in X_EW],
        [v.X_CB[:3, :3] for v in views],
        [v.X_CB[:3, 3].reshape(3, 1) for v in views],
        method=cv2.CALIB_HAND_EYE_PARK,
    )
    X_WC = np.eye(4)
    X_WC[:3, :3], X_WC[:3, 3] = nearest_rotation(np.asarray(R_WC, float)), np.asarray(p_WC, float).reshape(3)
    X_EB_each = [X @ X_WC @ v.X_CB for X, v in zip(X_EW, views, strict=True)]
    X_EB = np.eye(4)
    X_EB[:3, :3] = nearest_rotation(sum((X[:3, :3] for X in X_EB_each), np.zeros((3, 3))))
    X_EB[:3, 3] = np.mean([X[:3, 3] for X in X_EB_each], axis=0)
    return X_WC, X_EB


def _increment(X0: np.ndarray, delta: np.ndarray) -> np.ndarray:
    return X0 @ from_rvec_tvec(delta[:3], delta[3:])


def reprojection_errors(
    X_WC: np.ndarray,
    X_EB: np.ndarray,
    views: Sequence[HandEyeView],
    K: np.ndarray,
    distortion: np.ndarray,
    board: BoardSpec = BOARD,
) -> np.ndarray:
    """Pixel offsets, detected minus predicted through the hand, of every corner of every view.  # (N, 2)"""
    X_CW = inverse(X_WC)
    errors = []
    for v in views:
        X_CB = X_CW @ v.X_WE @ X_EB
        p_C = board.corners_B(v.corners.ids) @ X_CB[:3, :3].T + X_CB[:3, 3]
        errors.append(v.corners.uv - project_points(p_C, K, distortion))
    return np.concatenate(errors) if errors else np.zeros((0, 2))


def corner_errors_mm(
    X_WC: np.ndarray, X_EB: np.ndarray, views: Sequence[HandEyeView], board: BoardSpec = BOARD
) -> np.ndarray:
    """Distance in mm between every corner where the hand puts it and where the camera's PnP pose puts it.  # (N,)"""
    distances = []
    for v in views:
        p_B = board.corners_B(v.corners.ids)
        X_by_hand, X_by_camera = v.X_WE @ X_EB, X_WC @ v.X_CB
        p_hand = p_B @ X_by_hand[:3, :3].T + X_by_hand[:3, 3]
        p_camera = p_B @ X_by_camera[:3, :3].T + X_by_camera[:3, 3]
        distances.append(1000.0 * np.linalg.norm(p_hand - p_camera, axis=1))
    return np.concatenate(distances) if distances else np.zeros(0)


def refine_eye_to_hand(
    X_WC: np.ndarray,
    X_EB: np.ndarray,
    views: Sequence[HandEyeView],
    K: np.ndarray,
    distortion: np.ndarray,
    board: BoardSpec = BOARD,
) -> tuple[np.ndarray, np.ndarray]:
    """X_WC and X_EB that minimise the corners' reprojection error over `views` (robust to a stray corner)."""

    def residuals(delta: np.ndarray) -> np.ndarray:
        X_WC_i, X_EB_i = _increment(X_WC, delta[:6]), _increment(X_EB, delta[6:])
        return reprojection_errors(X_WC_i, X_EB_i, views, K, distortion, board).reshape(-1)

    fit = least_squares(residuals, np.zeros(12), loss="soft_l1", f_scale=1.0, x_scale="jac", xtol=1e-12, ftol=1e-12)
    return _increment(X_WC, fit.x[:6]), _increment(X_EB, fit.x[6:])


def solve_eye_to_hand(
    views: Sequence[HandEyeView], K: np.ndarray, distortion: np.ndarray, board: BoardSpec = BOARD
) -> HandEyeResult:
    """X_WC and X_EB from `views`: closed form, then refined on reprojection."""
    check_rotation_spread([v.X_WE for v in views])
    X_WC, X_EB = initial_eye_to_hand(views)
    X_WC, X_EB = refine_eye_to_hand(X_WC, X_EB, views, K, distortion, board)
    errors = reprojection_errors(X_WC, X_EB, views, K, distortion, board)
    return HandEyeResult(X_WC=X_WC, X_EB=X_EB, rms_px=rms(errors))


def rms(errors: np.ndarray) -> float:
    """Root mean square length of error vectors (N, D) or values (N,); 0 for none."""
    if errors.size == 0:
        return 0.0
    squared = np.sum(np.square(errors), axis=1) if errors.ndim == 2 else np.square(errors)
    return float(np.sqrt(np.mean(squared)))
