"""One calibration run: drive the hand through poses, capture a camera, detect the board, calibrate, check.

Where poses and images come from is a parameter (`CalibrationRig`): the simulated station (`sim_rig.py`) or a real
arm and cameras. The run never looks at the truth; a simulated rig knows it and the caller compares.

A quarter of the usable views (at least one) is held out: the calibration is fitted on the rest and the file
reports its error on the held-out views, in pixels and in millimetres, which is what a bad calibration (a board
slipping in the hand, a camera bumped between views, arm kinematics off) shows up in.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Protocol

import numpy as np

from sim.calibration.board import BOARD, BoardSpec
from sim.calibration.calibration_file import CalibrationFile, CameraCalibration, Residuals, ViewCounts
from sim.calibration.detection import BoardDetector, board_pose
from sim.calibration.hand_eye import (
    MIN_VIEWS,
    CalibrationError,
    HandEyeResult,
    HandEyeView,
    corner_errors_mm,
    reprojection_errors,
    rms,
    solve_eye_to_hand,
)
from sim.calibration.poses import hand_pose_candidates

HELDOUT_FRACTION = 0.25
POSES_PER_VIEW = 10  # give up on a camera after this many poses per wanted view (unreachable or board unseen)


@dataclass(frozen=True)
class CameraToCalibrate:
    """What is known of a camera before calibrating it: intrinsics, image size and a guess of its pose."""

    name: str
    K: np.ndarray  # (3, 3)
    distortion: np.ndarray  # OpenCV coefficients
    size_px: tuple[int, int]  # (width, height)
    X_WC_guess: np.ndarray  # (4, 4): where to aim the board


class CalibrationRig(Protocol):
    """A pose source and an image source."""

    workspace_W: tuple[np.ndarray, np.ndarray]  # box (lower, upper corner) the hand must stay in

    def cameras(self) -> list[CameraToCalibrate]:
        """The cameras this rig can capture."""
        ...

    def move_hand(self, X_WE: np.ndarray) -> np.ndarray | None:
        """Drive the hand to X_WE (4x4) and hold; the hand pose the arm measures there, None when unreachable."""
        ...

    def capture(self, camera: str) -> np.ndarray:
        """An RGB image (H, W, 3) uint8 from `camera` now."""
        ...


@dataclass(frozen=True)
class CameraResult:
    """A camera's entry of the calibration file and the fit behind it."""

    name: str
    calibration: CameraCalibration
    fit: HandEyeResult


def collect_views(
    camera: CameraToCalibrate,
    rig: CalibrationRig,
    hand_poses: Iterable[np.ndarray],
    n_views: int,
    detector: BoardDetector,
) -> tuple[list[HandEyeView], int]:
    """`n_views` views of the board from `camera` at the poses in turn (unreachable ones skipped): the views and
    how many poses showed too little of the board."""
    views: list[HandEyeView] = []
    rejected = 0
    for tried, X_WE_target in enumerate(hand_poses, start=1):
        if len(views) == n_views:
            break
        if tried > POSES_PER_VIEW * n_views:
            raise CalibrationError(
                f"camera {camera.name}: only {len(views)} of {n_views} views in {tried - 1} hand poses "
                f"({rejected} showed too little of the board)"
            )
        X_WE = rig.move_hand(X_WE_target)
        if X_WE is None:
            continue
        corners = detector.detect(rig.capture(camera.name))
        if corners is None:
            rejected += 1
            continue
        views.append(HandEyeView(X_WE=X_WE, corners=corners, X_CB=board_pose(corners, camera.K, camera.distortion)))
    return views, rejected


def split_views(n: int, heldout_fraction: float = HELDOUT_FRACTION) -> tuple[list[int], list[int]]:
    """Indices of the views to fit on and the views to hold out (spread over the run, never the first)."""
    n_heldout = max(1, round(n * heldout_fraction))
    if n - n_heldout < MIN_VIEWS:
        raise CalibrationError(f"need at least {MIN_VIEWS + 1} views to fit {MIN_VIEWS} and hold one out, got {n}")
    heldout = sorted({int(i) for i in np.linspace(0, n - 1, n_heldout + 2)[1:-1].round()})
    return [i for i in range(n) if i not in heldout], heldout


def calibrate_camera(
    camera: CameraToCalibrate, views: Sequence[HandEyeView], rejected: int = 0, board: BoardSpec = BOARD
) -> CameraResult:
    """Fit X_WC on most views, report residuals on the held-out rest; the file entry for `camera`."""
    train_idx, heldout_idx = split_views(len(views))
    train, heldout = [views[i] for i in train_idx], [views[i] for i in heldout_idx]
    fit = solve_eye_to_hand(train, camera.K, camera.distortion, board)
    residuals = Residuals(
        train_px=round(fit.rms_px, 4),
        heldout_px=round(rms(reprojection_errors(fit.X_WC, fit.X_EB, heldout, camera.K, camera.distortion)), 4),
        heldout_mm=round(rms(corner_errors_mm(fit.X_WC, fit.X_EB, heldout, board)), 4),
    )
    width, height = camera.size_px
    entry = CameraCalibration(
        width=width,
        height=height,
        K=np.asarray(camera.K, float).tolist(),
        distortion=np.asarray(camera.distortion, float).tolist(),
        X_WC=fit.X_WC.tolist(),
        X_EB=fit.X_EB.tolist(),
        date=datetime.now(UTC).replace(microsecond=0),
        board=describe(board),
        views=ViewCounts(train=len(train), heldout=len(heldout), rejected=rejected),
        residuals=residuals,
    )
    return CameraResult(name=camera.name, calibration=entry, fit=fit)


def describe(board: BoardSpec) -> str:
    """The board in words, for the file."""
    return (
        f"charuco {board.cols}x{board.rows}, {1000 * board.square_m:g} mm squares, "
        f"{1000 * board.marker_m:g} mm {board.dictionary} markers"
    )


def calibrate_cameras(
    rig: CalibrationRig, names: Sequence[str] | None = None, n_views: int = 12, seed: int = 0
) -> list[CameraResult]:
    """Calibrate the rig's cameras `names` (default: all) one after the other from `n_views` views each."""
    cameras = {c.name: c for c in rig.cameras()}
    unknown = [n for n in names or [] if n not in cameras]
    if unknown:
        raise CalibrationError(f"unknown camera {', '.join(unknown)}; the rig has {', '.join(cameras)}")
    detector = BoardDetector()
    results = []
    for k, name in enumerate(names or list(cameras)):
        camera = cameras[name]
        poses = hand_pose_candidates(camera.X_WC_guess, camera.K, camera.size_px, rig.workspace_W, seed=seed + k)
        views, rejected = collect_views(camera, rig, poses, n_views, detector)
        results.append(calibrate_camera(camera, views, rejected))
    return results


def calibration_file(results: Sequence[CameraResult]) -> CalibrationFile:
    """The file of these cameras' calibrations."""
    return CalibrationFile(cameras={r.name: r.calibration for r in results})


def pose_error(X_estimate: np.ndarray, X_true: np.ndarray) -> tuple[float, float]:
    """Translation error (mm) and rotation error (degrees) of an estimated 4x4 pose against the truth."""
    translation_mm = 1000.0 * float(np.linalg.norm(X_estimate[:3, 3] - X_true[:3, 3]))
    R = X_estimate[:3, :3].T @ X_true[:3, :3]
    sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    cos = (np.trace(R) - 1.0) / 2.0
    return translation_mm, float(np.rad2deg(np.arctan2(sin, cos)))  # exact for small angles, unlike arccos
