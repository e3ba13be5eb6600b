"""Object masks by 3D background subtraction: what the depth camera sees above the table, minus the robot.

Only the live depth image, the camera's calibration and the recorded hand pose are used (no labels, no CAD).
Every pixel is back-projected; a point belongs to the object when it is above the table plane by a margin,
below a height limit (higher points are the arm), inside the workspace box, and outside the boxes that bound
the gripper and the wrist in the hand frame E. A small morphological opening and a component filter remove
specks left at depth edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ml.correspondence.matches import backproject_image, transform_points

# Gripper geometry in the grasp frame E (sim/models/wsg50.sdf): E is 0.113 m from the palm's mounting face
# along +z (the approach axis, palm -> finger tips); the palm box 0.146 x 0.05 x 0.073 m spans z in
# [-0.113, -0.040]; the fingers (0.02 x 0.02 x 0.08 m) span z in [-0.040, 0.040], their inner faces at
# x = -/+ width / 2 and their bodies 0.02 m outside that.
MOUNT_Z_E = -0.113
PALM_HALF_XY = (0.073, 0.025)
PALM_BOTTOM_Z_E = -0.040
FINGER_TIP_Z_E = 0.040
FINGER_SIZE_M = 0.02
MAX_WIDTH_M = 0.110
# The iiwa's link 7 and link 6 above the mounting face: cylinders of radius <= 0.06 m, 0.126 m to joint 6.
WRIST_RADIUS_M = 0.06
WRIST_LENGTH_M = 0.126


@dataclass(frozen=True)
class MaskConfig:
    """How object points are told apart from the table, the arm and the gripper."""

    table_z_m: float = 0.0  # height of the table plane in world
    min_height_m: float = 0.004  # points closer to the table than this are table
    max_height_m: float = 0.15  # points higher than this are the arm
    workspace_min_xy: tuple[float, float] = (0.25, -0.45)
    workspace_max_xy: tuple[float, float] = (0.95, 0.45)
    hand_margin_m: float = 0.005  # grows the gripper and wrist boxes on every side but the finger tips
    tip_margin_m: float = 0.002  # grows the boxes beyond the finger tips (the hand may hover just above an object)
    opening_px: int = 1  # radius of the square opening element (0: no opening)
    min_component_fraction: float = 0.05  # drop components smaller than this fraction of the largest (0: keep all)

    def __post_init__(self) -> None:
        if not self.min_height_m < self.max_height_m:
            raise ValueError(f"min_height_m ({self.min_height_m}) must be below max_height_m ({self.max_height_m})")
        if not all(lo < hi for lo, hi in zip(self.workspace_min_xy, self.workspace_max_xy, strict=True)):
            raise ValueError(f"workspace_min_xy {self.workspace_min_xy} must be below workspace_max_xy")
        for name in ("hand_margin_m", "tip_margin_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.opening_px < 0:
            raise ValueError(f"opening_px must be >= 0, got {self.opening_px}")
        if not 0.0 <= self.min_component_fraction <= 1.0:
            raise ValueError(f"min_component_fraction must be in [0, 1], got {self.min_component_fraction}")


def hand_boxes_E(gripper_width_m: float | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes (min corner, max corner) in frame E that hold the gripper and the wrist above it.

    Without `gripper_width_m` the finger box spans the whole stroke.
    """
    width = MAX_WIDTH_M if gripper_width_m is None else float(np.clip(gripper_width_m, 0.0, MAX_WIDTH_M))
    finger_x = width / 2 + FINGER_SIZE_M
    half_finger = FINGER_SIZE_M / 2
    return [
        (np.array([-finger_x, -half_finger, PALM_BOTTOM_Z_E]), np.array([finger_x, half_finger, FINGER_TIP_Z_E])),
        (
            np.array([-PALM_HALF_XY[0], -PALM_HALF_XY[1], MOUNT_Z_E]),
            np.array([PALM_HALF_XY[0], PALM_HALF_XY[1], PALM_BOTTOM_Z_E]),
        ),
        (
            np.array([-WRIST_RADIUS_M, -WRIST_RADIUS_M, MOUNT_Z_E - WRIST_LENGTH_M]),
            np.array([WRIST_RADIUS_M, WRIST_RADIUS_M, MOUNT_Z_E]),
        ),
    ]


def hand_points(
    p_W: np.ndarray,
    X_WE: np.ndarray,
    margin_m: float = 0.0,
    tip_margin_m: float | None = None,
    gripper_width_m: float | None = None,
) -> np.ndarray:
    """Which world points `p_W` (..., 3) lie in the gripper or wrist boxes of a hand at pose `X_WE`: (...) bool.

    The boxes grow by `margin_m` on every side, except beyond the finger tips (+z of E): `tip_margin_m` there.
    """
    tip = margin_m if tip_margin_m is None else tip_margin_m
    grow_lo = np.full(3, margin_m)
    grow_hi = np.array([margin_m, margin_m, tip])
    p_E = transform_points(np.linalg.inv(X_WE), p_W)
    inside = np.zeros(p_W.shape[:-1], dtype=bool)
    for lo, hi in hand_boxes_E(gripper_width_m):
        inside |= np.all((p_E >= lo - grow_lo) & (p_E <= hi + grow_hi), axis=-1)
    return inside


def object_mask(
    depth_mm: np.ndarray,
    K: np.ndarray,
    X_WC: np.ndarray,
    X_WE: np.ndarray | None = None,
    config: MaskConfig = MaskConfig(),
    gripper_width_m: float | None = None,
) -> np.ndarray:
    """Pixels (H, W) bool that see an object on the table, from one depth image of a calibrated camera.

    `X_WE` is the recorded hand pose; without it only the height limit removes the robot.
    """
    p_W, valid = backproject_image(depth_mm, K, X_WC)  # (H, W, 3), (H, W)
    height = p_W[..., 2] - config.table_z_m
    lo, hi = config.workspace_min_xy, config.workspace_max_xy
    mask = valid & (height > config.min_height_m) & (height < config.max_height_m)
    mask &= (p_W[..., 0] >= lo[0]) & (p_W[..., 0] <= hi[0]) & (p_W[..., 1] >= lo[1]) & (p_W[..., 1] <= hi[1])
    if X_WE is not None:
        rows, cols = np.nonzero(mask)  # only the candidates: usually a small part of the image
        hand = hand_points(p_W[rows, cols], X_WE, config.hand_margin_m, config.tip_margin_m, gripper_width_m)
        mask[rows[hand], cols[hand]] = False
    if config.opening_px > 0:
        mask = opening(mask, config.opening_px)
    if config.min_component_fraction > 0:
        mask = keep_large_components(mask, config.min_component_fraction)
    return mask


def robot_pixels(
    depth_mm: np.ndarray,
    K: np.ndarray,
    X_WC: np.ndarray,
    X_WE: np.ndarray,
    gripper_width_m: float | None = None,
    config: MaskConfig = MaskConfig(),
    margin_m: float = 0.01,
    tip_margin_m: float = 0.002,
) -> np.ndarray:
    """Pixels (H, W) bool that see the robot: inside the hand's boxes at `X_WE` (grown by `margin_m`, by
    `tip_margin_m` beyond the finger tips, which may hover just above an object), higher
    above the table than any object (the arm), or above the table outside the workspace (the arm's base).
    From the depth image, the calibration and the hand pose only."""
    p_W, valid = backproject_image(depth_mm, K, X_WC)
    height = p_W[..., 2] - config.table_z_m
    lo, hi = config.workspace_min_xy, config.workspace_max_xy
    inside = (p_W[..., 0] >= lo[0]) & (p_W[..., 0] <= hi[0]) & (p_W[..., 1] >= lo[1]) & (p_W[..., 1] <= hi[1])
    above = valid & (height > config.min_height_m)
    robot = above & ((height >= config.max_height_m) | ~inside)
    rows, cols = np.nonzero(above & ~robot)  # the hand may be anywhere above the table
    hand = hand_points(p_W[rows, cols], X_WE, margin_m, tip_margin_m, gripper_width_m)
    robot[rows[hand], cols[hand]] = True
    return robot


def _max_filter(image: np.ndarray, radius: int, outside: int | bool) -> np.ndarray:
    """Maximum over the (2 radius + 1)^2 square around each pixel, `outside` beyond the image (separable).

    Plain numpy on the small crops used here: torch's pooling threads stall on a busy machine.
    """
    H, W = image.shape
    padded = np.full((H + 2 * radius, W + 2 * radius), outside, dtype=image.dtype)
    padded[radius : radius + H, radius : radius + W] = image
    rows = padded[:, 0:W].copy()
    for k in range(1, 2 * radius + 1):
        np.maximum(rows, padded[:, k : k + W], out=rows)
    out = rows[0:H].copy()
    for k in range(1, 2 * radius + 1):
        np.maximum(out, rows[k : k + H], out=out)
    return out


def _support(mask: np.ndarray, pad: int) -> tuple[slice, slice]:
    """The bounding box of `mask`'s true pixels grown by `pad` (clipped to the image): the work area of filters."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    H, W = mask.shape
    return (
        slice(max(int(rows[0]) - pad, 0), min(int(rows[-1]) + pad + 1, H)),
        slice(max(int(cols[0]) - pad, 0), min(int(cols[-1]) + pad + 1, W)),
    )


def opening(mask: np.ndarray, radius: int = 1) -> np.ndarray:
    """Morphological opening of `mask` (H, W) with a (2 radius + 1)^2 square: removes specks and thin slivers."""
    out = np.zeros(mask.shape, dtype=bool)
    if not mask.any():
        return out
    # The result lies inside the mask, so only its bounding box (plus the element's reach) is filtered.
    box = _support(mask, radius)
    crop = mask[box].astype(bool)
    eroded = ~_max_filter(~crop, radius, outside=False)  # off-image counts as on: the border does not erode
    out[box] = _max_filter(eroded, radius, outside=False)
    return out


def connected_components(mask: np.ndarray) -> np.ndarray:
    """8-connected components of `mask` (H, W): labels (H, W) int64, 0 off the mask, ids 1.. not consecutive."""
    out = np.zeros(mask.shape, dtype=np.int64)
    if not mask.any():
        return out
    box = _support(mask, 0)
    on = mask[box].astype(bool)
    H, W = on.shape
    # Each pixel starts with its own id (index + 1) and takes the largest id around it until nothing changes.
    labels = np.where(on, np.arange(1, H * W + 1, dtype=np.int64).reshape(H, W), 0)
    while True:
        grown = np.where(on, _max_filter(labels, 1, outside=0), 0)
        # Jump: a pixel's id names another pixel of its component whose id is at least as large; take that one.
        flat = grown.reshape(-1)
        grown = np.maximum(grown, np.where(on, flat[np.maximum(flat - 1, 0)].reshape(H, W), 0))
        if np.array_equal(grown, labels):
            out[box] = labels
            return out
        labels = grown


def keep_large_components(mask: np.ndarray, min_fraction: float) -> np.ndarray:
    """`mask` without the components smaller than `min_fraction` of its largest one."""
    if not mask.any():
        return mask
    labels = connected_components(mask)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    keep = sizes >= min_fraction * sizes.max()
    keep[0] = False
    return keep[labels]


def mask_iou(pred: np.ndarray, truth: np.ndarray) -> float:
    """Intersection over union of two boolean masks; 1.0 when both are empty."""
    union = np.logical_or(pred, truth).sum()
    if union == 0:
        return 1.0
    return float(np.logical_and(pred, truth).sum() / union)
