"""What a task does at run time: sample configurations, say where the target is, judge the outcome.

Everything here reads the task's config (sim/tasks.py); no task is a subclass.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from sim.tasks import TaskConfig, TruncatedGaussian, Uniform

# The hand points straight down, its x axis against the object's x axis (as at the arm's home): R_OE = Rz(pi) Rx(pi).
R_OE_DOWN = RotationMatrix(RollPitchYaw(np.pi, 0.0, np.pi))
REACH_HEIGHT_ABOVE_TOP_M = 0.05  # the reach target: this far above the centre of the box's top face


@dataclass(frozen=True)
class ObjectConfig:
    """An initial object configuration: offset (x, y) in metres from the nominal table point, and yaw."""

    x: float
    y: float
    yaw_deg: float

    def as_dict(self) -> dict[str, float]:
        return {"x": self.x, "y": self.y, "yaw_deg": self.yaw_deg}


def sample_configuration(dist: TruncatedGaussian | Uniform, rng: np.random.Generator) -> ObjectConfig:
    """Draw one configuration: a truncated Gaussian (rejection sampling) or a uniform box, and a uniform yaw."""
    lo_yaw, hi_yaw = dist.yaw_range_deg
    yaw = float(rng.uniform(lo_yaw, hi_yaw)) if hi_yaw > lo_yaw else float(lo_yaw)
    half = np.asarray(dist.half_extent_xy, float)
    if isinstance(dist, Uniform):
        xy = np.asarray(dist.center_xy, float) + rng.uniform(-half, half)
        return ObjectConfig(float(xy[0]), float(xy[1]), yaw)
    mean, sigma = np.asarray(dist.mean_xy, float), np.asarray(dist.sigma_xy, float)
    while True:  # acceptance is > 30% for any truncation of at least 1 sigma
        xy = rng.normal(mean, sigma)
        if np.all(np.abs(xy - mean) <= half):
            return ObjectConfig(float(xy[0]), float(xy[1]), yaw)


def configurations(task: TaskConfig, split: str, seed: int, count: int) -> list[ObjectConfig]:
    """`count` configurations of `split` ("train" or "test"), episode i drawn from seed + i alone."""
    dist = task.train if split == "train" else task.test
    return [sample_configuration(dist, np.random.default_rng([seed + i, 7])) for i in range(count)]


@dataclass(frozen=True)
class Outcome:
    """How an episode ended, judged by the task's criterion."""

    success: bool
    translation_error_m: float
    rotation_error_deg: float
    score: float  # the success map's colour: min(0, eps - (d_translation + d_rotation)), cut at -2
    detail: str


def reach_target(X_WO: RigidTransform, object_height_m: float) -> RigidTransform:
    """The hand pose a reach task asks for: above the object's top face, pointing down, aligned with it."""
    yaw = RollPitchYaw(X_WO.rotation()).yaw_angle()
    R_WO_flat = RotationMatrix(RollPitchYaw(0.0, 0.0, yaw))
    p = X_WO.translation() + np.array([0.0, 0.0, object_height_m / 2.0 + REACH_HEIGHT_ABOVE_TOP_M])
    return RigidTransform(R_WO_flat @ R_OE_DOWN, p)


def yaw_deg(X: RigidTransform) -> float:
    """Yaw of a pose in degrees."""
    return float(np.rad2deg(RollPitchYaw(X.rotation()).yaw_angle()))


def outcome_score(task: TaskConfig, d_translation_m: float, d_rotation_deg: float) -> float:
    """The success map colour of a configuration: min(0, eps - (cm + degrees of error)), cut at -2 (Fig. 3)."""
    error = d_translation_m * 100.0 + d_rotation_deg
    return float(max(-2.0, min(0.0, task.score_epsilon - error)))


def judge(
    task: TaskConfig,
    nominal_W: tuple[float, float, float],
    X_WE: RigidTransform,
    X_WO: RigidTransform,
    object_height_m: float,
) -> Outcome:
    """Judge the final state of an episode of `task`."""
    s = task.success
    if task.kind in ("reach_t", "reach_tr"):
        target = reach_target(X_WO, object_height_m)
        d_t = float(np.linalg.norm(X_WE.translation() - target.translation()))
        d_r = float(np.rad2deg((target.rotation().inverse() @ X_WE.rotation()).ToAngleAxis().angle()))
        ok = d_t <= (s.max_translation_m or np.inf) and d_r <= (s.max_rotation_deg or np.inf)
        return Outcome(
            ok, d_t, d_r, outcome_score(task, d_t, d_r), f"hand {d_t * 100:.2f} cm, {d_r:.2f} deg from target"
        )
    if task.kind == "push_box":
        line_x = nominal_W[0] + (s.finish_line_x or 0.0)
        beyond = float(X_WO.translation()[0] - line_x)
        d_t = max(0.0, -beyond)
        d_r = abs(yaw_deg(X_WO))
        ok = beyond >= 0.0 and d_r <= (s.max_rotation_deg or np.inf)
        return Outcome(
            ok, d_t, d_r, outcome_score(task, d_t, d_r), f"{beyond * 100:+.1f} cm past the line, yaw {d_r:.2f} deg"
        )
    goal = np.asarray(push_goal_W(task, nominal_W))
    d_t = float(np.linalg.norm(X_WO.translation()[:2] - goal[:2]))
    ok = d_t <= (s.max_translation_m or np.inf)
    return Outcome(ok, d_t, 0.0, outcome_score(task, d_t, 0.0), f"plate centre {d_t * 100:.2f} cm from the goal")


def push_goal_W(task: TaskConfig, nominal_W: tuple[float, float, float]) -> tuple[float, float]:
    """The plate's goal (x, y) in world frame."""
    gx, gy = task.goal_xy
    return (nominal_W[0] + gx, nominal_W[1] + gy)
