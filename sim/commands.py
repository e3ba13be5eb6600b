"""The action space, the robot observation and the clamps every command passes through.

Action (7): `T_delta` = commanded end-effector pose relative to the current one — translation xyz in metres and
rotation as an axis-angle vector in radians, both expressed in the world frame (p_cmd = p_WE + dp,
R_cmd = R_delta R_WE) — and the commanded gripper width in metres. The global setpoint X_WE_cmd is what the
controller tracks; the relative action is recomputed from it when the hand pose is perturbed (noise augmentation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RotationMatrix

from sim.scenario import ControllerConfig

ACTION_DIM = 7
O_ROBOT_DIM = 13
HAND_POINTS_E = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])  # three points on the hand, frame E


def rotation_vector(R: RotationMatrix) -> np.ndarray:
    """Axis-angle vector (axis * angle, radians) of `R`."""
    aa = R.ToAngleAxis()
    return np.asarray(aa.axis()) * aa.angle()


def rotation_from_vector(w: np.ndarray) -> RotationMatrix:
    """Rotation whose axis-angle vector is `w` (radians)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return RotationMatrix()
    return RotationMatrix(AngleAxis(angle, np.asarray(w, float) / angle))


def setpoint_from_action(X_WE: RigidTransform, action: np.ndarray) -> tuple[RigidTransform, float]:
    """The global setpoint (X_WE_cmd, width) that `action` asks for from the current hand pose `X_WE`."""
    action = np.asarray(action, float)
    if action.shape != (ACTION_DIM,):
        raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
    R_cmd = rotation_from_vector(action[3:6]) @ X_WE.rotation()
    return RigidTransform(R_cmd, X_WE.translation() + action[:3]), float(action[6])


def action_from_setpoint(X_WE: RigidTransform, X_WE_cmd: RigidTransform, width_m: float) -> np.ndarray:
    """The relative action that moves the hand from `X_WE` to `X_WE_cmd` (inverse of `setpoint_from_action`)."""
    dp = X_WE_cmd.translation() - X_WE.translation()
    dR = X_WE_cmd.rotation() @ X_WE.rotation().inverse()
    return np.concatenate([dp, rotation_vector(dR), [width_m]])


@dataclass(frozen=True)
class Clamped:
    """A setpoint after the clamps, and whether any clamp changed it."""

    X_WE_cmd: RigidTransform
    width_m: float
    clamped: bool


def clamp_setpoint(X_WE: RigidTransform, X_WE_cmd: RigidTransform, width_m: float, limits: ControllerConfig) -> Clamped:
    """Limit one command: translation and rotation per step, the workspace box, the gripper's stroke."""
    p, p_cmd = X_WE.translation(), X_WE_cmd.translation()
    dp = p_cmd - p
    step = float(np.linalg.norm(dp))
    changed = False
    if step > limits.max_step_translation_m:
        dp *= limits.max_step_translation_m / step
        changed = True
    p_new = np.clip(p + dp, limits.workspace_min_W, limits.workspace_max_W)
    changed |= not np.allclose(p_new, p + dp)
    dR = X_WE_cmd.rotation() @ X_WE.rotation().inverse()
    w = rotation_vector(dR)
    angle = float(np.linalg.norm(w))
    max_angle = np.deg2rad(limits.max_step_rotation_deg)
    if angle > max_angle:
        w *= max_angle / angle
        changed = True
    R_new = rotation_from_vector(w) @ X_WE.rotation()
    width = float(np.clip(width_m, limits.gripper_min_width_m, limits.gripper_max_width_m))
    changed |= width != width_m
    return Clamped(RigidTransform(R_new, p_new), width, changed)


def ramp_point(start: RigidTransform, target: RigidTransform, s: float) -> RigidTransform:
    """The pose a fraction `s` (0..1) of the way from `start` to `target`: straight in position, about one axis in
    rotation (how a setpoint ramp moves the tracked pose over a control period)."""
    w = rotation_vector(target.rotation() @ start.rotation().inverse())
    p = start.translation() + s * (target.translation() - start.translation())
    return RigidTransform(rotation_from_vector(s * w) @ start.rotation(), p)


def robot_observation(X_WE: RigidTransform, R_WE_start: RotationMatrix, width_m: float) -> np.ndarray:
    """o_robot (13): three hand points in world (9), hand rotation relative to its start (3), gripper width (1)."""
    points_W = (X_WE.rotation().matrix() @ HAND_POINTS_E.T).T + X_WE.translation()
    relative = R_WE_start.inverse() @ X_WE.rotation()
    return np.concatenate([points_W.reshape(-1), rotation_vector(relative), [width_m]])


@dataclass(frozen=True)
class ExecutionNoise:
    """Gaussian noise added to the setpoint that is executed while the recorded one stays the controller's.

    Demonstrations recorded this way (DART, Laskey et al. 2017) visit the states next to the expert's path and show
    the expert's correction from each, which a cloned policy needs once its own small errors take it off that path.
    Zero standard deviations leave every command as it is.
    """

    translation_m: float = 0.0  # standard deviation per axis
    rotation_deg: float = 0.0  # standard deviation per axis of the rotation vector

    @property
    def enabled(self) -> bool:
        return self.translation_m > 0.0 or self.rotation_deg > 0.0

    def perturb(self, X_WE_cmd: RigidTransform, rng: np.random.Generator) -> RigidTransform:
        dp = rng.normal(0.0, self.translation_m, 3) if self.translation_m > 0.0 else np.zeros(3)
        w = rng.normal(0.0, np.deg2rad(self.rotation_deg), 3) if self.rotation_deg > 0.0 else np.zeros(3)
        return RigidTransform(rotation_from_vector(w) @ X_WE_cmd.rotation(), X_WE_cmd.translation() + dp)
