"""The calibration board: a ChArUco pattern on a thin plate, held by the gripper.

Board frame B (OpenCV's): origin at the pattern's top-left corner, x along its columns, y along its rows (down the
printed image), z into the plate, so the printed face is the plane z = 0 seen from -z. Corner j of the chessboard
(row-major over the inner corners) is at ((j % (cols - 1) + 1) * square, (j // (cols - 1) + 1) * square, 0).

On the simulated hand (scenario `calibration_board: true`) the plate hangs below the finger tips in the gripper's
x-z plane, its printed face towards the gripper's +y, the pattern's rows running along the approach axis; its pose
in the gripper's `body` frame is `X_GB` below. The calibration never uses it: it estimates the board in the hand,
X_EB, together with the camera, and a test compares both with the truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: `cols` x `rows` squares of `square_m`, markers of `marker_m` from an OpenCV dictionary.

    An odd number of rows: OpenCV 4.6 changed the pattern of even-row boards, and a mismatch finds no corners.
    """

    cols: int = 7
    rows: int = 5
    square_m: float = 0.024
    marker_m: float = 0.018
    dictionary: str = "DICT_4X4_50"
    margin_m: float = 0.009  # white border of the printed plate around the pattern
    thickness_m: float = 0.004

    @property
    def size_m(self) -> tuple[float, float]:
        """Width and height of the pattern (without the margin)."""
        return (self.cols * self.square_m, self.rows * self.square_m)

    @property
    def num_corners(self) -> int:
        """Inner chessboard corners: the points a view can see."""
        return (self.cols - 1) * (self.rows - 1)

    def corners_B(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Chessboard corners `ids` (default: all) in the board frame.  # (N, 3)"""
        j = np.arange(self.num_corners) if ids is None else np.asarray(ids, int).reshape(-1)
        if j.size and (j.min() < 0 or j.max() >= self.num_corners):
            raise ValueError(f"corner ids must be in 0..{self.num_corners - 1}, got {j.min()}..{j.max()}")
        x = (j % (self.cols - 1) + 1) * self.square_m
        y = (j // (self.cols - 1) + 1) * self.square_m
        return np.column_stack([x, y, np.zeros_like(x, dtype=float)])

    def cv_board(self) -> Any:
        """The OpenCV `CharucoBoard` of this spec."""
        import cv2

        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_m, self.marker_m, dictionary)

    def image(self, px_per_square: int = 64) -> np.ndarray:
        """The printed face, margin included, `px_per_square` pixels per square.  # (H, W) uint8

        The pattern's squares fall on whole pixels, so texture coordinates map board lengths exactly."""
        margin_px = round(self.margin_m / self.square_m * px_per_square)
        if abs(margin_px * self.square_m / px_per_square - self.margin_m) > 1e-9:
            raise ValueError(f"margin {self.margin_m} m is not a whole number of pixels at {px_per_square} px/square")
        size = (self.cols * px_per_square + 2 * margin_px, self.rows * px_per_square + 2 * margin_px)
        image: np.ndarray = self.cv_board().generateImage(size, marginSize=margin_px, borderBits=1)
        return image


BOARD = BoardSpec()

# The board in the gripper's `body` frame (wsg50.sdf): the pattern's x along the fingers' opening axis (body x),
# its rows along the approach axis (body +z), so z_B = x_B x y_B = -y_body and the printed face looks along
# +y_body. It hangs 2.5 cm below the finger tips (body z = 0.153 m), centred on the fingers.
FINGER_TIP_Z_M = 0.153
_TOP_Z_M = FINGER_TIP_Z_M + 0.025 + BOARD.margin_m
X_GB = RigidTransform(
    RotationMatrix(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])),
    np.array([-BOARD.size_m[0] / 2.0, 0.0, _TOP_Z_M]),
)
