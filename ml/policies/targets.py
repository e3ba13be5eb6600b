"""Behaviour-cloning targets: the robot observation and the action recomputed from the hand pose, with noise.

Noise augmentation (PAPER): perturb the measured hand pose and gripper width, keep the GLOBAL setpoint
(X_WE_cmd, width_cmd), and recompute o_robot and the relative action from the perturbed pose, so the policy
learns to correct its own errors. Everything here works on batches of numpy arrays (scipy's Rotation).

The loss is ||a* - pi||^2 + 0.1 ||a* - pi||_1 on the scaled action. The paper's scale makes 1 m of translation,
0.1 rad of rotation and 1 m of gripper width weigh the same; on 10 Hz per-step actions (about 1.5 cm and 0.05 rad)
that leaves translation errors ~50 times lighter than rotation errors, and an MLP then does not learn translation
at all (measured on reach_tr), so the cpu preset weighs 1 cm = 0.1 rad = 1 cm instead.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor

from sim.commands import HAND_POINTS_E

PAPER_SCALE = (1.0, 10.0, 1.0)  # weights of translation (per m), rotation (per rad), gripper (per m)
L1_WEIGHT = 0.1


def robot_observations(X_WE: np.ndarray, R_WE_start: np.ndarray, width_m: np.ndarray) -> np.ndarray:
    """o_robot (B, 13) of hand poses X_WE (B, 4, 4), start rotations (B, 3, 3) and gripper widths (B,).

    The batch form of `sim.commands.robot_observation`: three hand points in world (9), the hand's rotation
    relative to its start as an axis-angle vector (3), the gripper width (1).
    """
    R, p = X_WE[:, :3, :3], X_WE[:, :3, 3]
    points = np.einsum("bij,kj->bki", R, HAND_POINTS_E) + p[:, None, :]
    relative = Rotation.from_matrix(np.einsum("bji,bjk->bik", R_WE_start, R)).as_rotvec()
    return np.concatenate([points.reshape(len(X_WE), 9), relative, width_m[:, None]], axis=1)


def actions_from_setpoints(X_WE: np.ndarray, X_WE_cmd: np.ndarray, width_cmd_m: np.ndarray) -> np.ndarray:
    """Relative actions (B, 7) from hand poses (B, 4, 4) to global setpoints (B, 4, 4) and commanded widths (B,).

    The batch form of `sim.commands.action_from_setpoint`: world-frame translation, R_cmd R^T as axis-angle.
    """
    dp = X_WE_cmd[:, :3, 3] - X_WE[:, :3, 3]
    dR = np.einsum("bij,bkj->bik", X_WE_cmd[:, :3, :3], X_WE[:, :3, :3])
    return np.concatenate([dp, Rotation.from_matrix(dR).as_rotvec(), width_cmd_m[:, None]], axis=1)


def perturb_hand(
    X_WE: np.ndarray,
    width_m: np.ndarray,
    rng: np.random.Generator,
    translation_m: float,
    rotation_deg: float,
    gripper_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Hand poses (B, 4, 4) and widths (B,) with Gaussian noise per axis (translation, axis-angle, width)."""
    b = len(X_WE)
    noisy = X_WE.copy()
    noisy[:, :3, 3] += rng.normal(0.0, translation_m, (b, 3))
    turn = Rotation.from_rotvec(rng.normal(0.0, np.deg2rad(rotation_deg), (b, 3))).as_matrix()
    noisy[:, :3, :3] = turn @ X_WE[:, :3, :3]
    return noisy, width_m + rng.normal(0.0, gripper_m, b)


def keypoint_noise(shape: tuple[int, ...], width: int, height: int, px: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise of `px` pixels for 2D keypoints z (..., 2P) laid out (u, v, u, v, ...) in [-1, 1] units of a
    width x height image (2 / width per pixel in u, 2 / height in v)."""
    if shape[-1] % 2:
        raise ValueError(f"2D keypoints have an even length, got {shape[-1]}")
    per_pixel = np.tile([2.0 / width, 2.0 / height], shape[-1] // 2)
    return rng.standard_normal(shape) * px * per_pixel


def scaled(action: Tensor, scale: tuple[float, float, float] = PAPER_SCALE) -> Tensor:
    """Actions (..., 7) in the loss's units: translation, rotation and gripper times their `scale`."""
    t, r, g = scale
    return action * torch.tensor([t, t, t, r, r, r, g], dtype=action.dtype, device=action.device)


def bc_per_sample(predicted: Tensor, target: Tensor, scale: tuple[float, float, float] = PAPER_SCALE) -> Tensor:
    """||s(a* - a)||^2 + 0.1 ||s(a* - a)||_1 of each sample (...,) (s: `scale`)."""
    diff = scaled(predicted - target, scale)
    return diff.pow(2).sum(-1) + L1_WEIGHT * diff.abs().sum(-1)


def bc_loss(
    predicted: Tensor,
    target: Tensor,
    weights: Tensor | None = None,
    scale: tuple[float, float, float] = PAPER_SCALE,
) -> Tensor:
    """Mean over samples of ||s(a* - a)||^2 + 0.1 ||s(a* - a)||_1 (s: `scale`); `weights` masks samples."""
    per_sample = bc_per_sample(predicted, target, scale)
    if weights is None:
        return per_sample.mean()
    return (per_sample * weights).sum() / weights.sum().clamp(min=1.0)
