"""The paper's four simulated tasks as data: object, configuration distributions, success criterion.

A task is a config, not a subclass. Distances in metres, angles in degrees (`_deg`), the box centre on the table
is the origin of the (x, y) configuration space.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

TaskKindName = Literal["reach_t", "reach_tr", "push_box", "push_plate"]


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class TruncatedGaussian(_Config):
    """Train distribution of the object's (x, y): a Gaussian truncated to a box around its mean."""

    mean_xy: tuple[float, float] = (0.0, 0.0)
    sigma_xy: tuple[float, float] = (0.05, 0.10)
    half_extent_xy: tuple[float, float] = (0.05, 0.20)
    yaw_range_deg: tuple[float, float] = (0.0, 0.0)


class Uniform(_Config):
    """Test distribution: uniform over a box in (x, y) and an interval in yaw."""

    center_xy: tuple[float, float] = (0.0, 0.0)
    half_extent_xy: tuple[float, float] = (0.05, 0.20)
    yaw_range_deg: tuple[float, float] = (0.0, 0.0)


class Disturbances(_Config):
    """Random pushes on the object: with `probability` per second, a force impulse of up to `max_force_n`."""

    enabled: bool = False
    probability_per_s: float = Field(default=0.0, ge=0.0)
    max_force_n: float = Field(default=0.0, ge=0.0)
    duration_s: float = Field(default=0.1, gt=0.0, le=60.0)
    active_until_fraction: float = Field(
        default=0.6, ge=0.0, le=1.0, description="No new pushes after this fraction of the time limit."
    )


class SuccessCriterion(_Config):
    """Thresholds on the final errors; `None` means that error is not checked."""

    max_translation_m: float | None = None
    max_rotation_deg: float | None = None
    finish_line_x: float | None = Field(default=None, description="Object must end beyond this x (push box).")


class TaskConfig(_Config):
    """Everything that defines one task."""

    kind: TaskKindName
    object: Literal["sugar_box", "plate"]
    train: TruncatedGaussian = TruncatedGaussian()
    test: Uniform = Uniform()
    success: SuccessCriterion = SuccessCriterion()
    disturbances: Disturbances = Disturbances()
    goal_xy: tuple[float, float] = Field(default=(0.10, 0.0), description="Push goal, from the nominal point.")
    time_limit_s: float = Field(default=10.0, gt=0.0, le=600.0, description="Episode length limit (sizes recordings).")
    score_epsilon: float = Field(default=1.0, description="eps of the success map's min(0, eps - error) colour.")


def paper_tasks() -> dict[str, tuple[TaskConfig, str]]:
    """The four tasks of the paper's simulation experiments, by name, with a description."""
    yaw = (-30.0, 30.0)
    # Pushes (magnitude uniform in [0.5, 1] x max, 0.1 s) sized to the object's sliding friction mu m g:
    # plate 0.44 * 0.3 kg * g = 1.3 N, so 2.5 N max moves a resting plate up to ~4 cm; box 0.5 * 0.514 kg * g =
    # 2.5 N, so 4 N max moves a resting box up to ~2.5 cm (most pushes) and deflects it whenever it is sliding.
    # Stronger box pushes (5 N) can throw it back out of the arm's reach (the elbow limit, ~0.4 m).
    plate_pushes = Disturbances(enabled=True, probability_per_s=0.3, max_force_n=2.5)
    box_pushes = Disturbances(enabled=True, probability_per_s=0.3, max_force_n=4.0)
    return {
        "reach_t": (
            TaskConfig(
                kind="reach_t",
                object="sugar_box",
                success=SuccessCriterion(max_translation_m=0.012),
            ),
            "Reach T only: move the hand to a target pose relative to the sugar box; the box varies in "
            "translation. Success within 1.2 cm.",
        ),
        "reach_tr": (
            TaskConfig(
                kind="reach_tr",
                object="sugar_box",
                train=TruncatedGaussian(yaw_range_deg=yaw),
                test=Uniform(yaw_range_deg=yaw),
                success=SuccessCriterion(max_translation_m=0.012, max_rotation_deg=2.0),
            ),
            "Reach T + R: as Reach T, the box also varies in yaw (uniform in [-30, 30] degrees). "
            "Success within 1.2 cm and 2 degrees.",
        ),
        "push_box": (
            TaskConfig(
                kind="push_box",
                object="sugar_box",
                success=SuccessCriterion(max_rotation_deg=2.0, finish_line_x=0.20),
                disturbances=box_pushes,
                time_limit_s=20.0,
            ),
            "Push box: push the sugar box in +x across a finish line 20 cm beyond the nominal point (the box "
            "travels 15-25 cm; further out the hand would leave the arm's reach) under random pushes of 2-4 N "
            "(its sliding friction is 2.5 N). Success when it is past the finish line with final yaw within "
            "2 degrees of the target (0).",
        ),
        "push_plate": (
            TaskConfig(
                kind="push_plate",
                object="plate",
                success=SuccessCriterion(max_translation_m=0.01),
                goal_xy=(0.0, 0.0),
                disturbances=plate_pushes,
                time_limit_s=20.0,
            ),
            "Push plate: push a plate to a goal at the centre of the start distribution under random pushes "
            "of 1.25-2.5 N (its sliding friction is 1.3 N). The goal is central so that the hand can reach "
            "round the plate to push it back after a disturbance; 10 cm further out, that side of the plate is "
            "beyond the arm's reach. Success when the plate centre is within 1 cm of the goal.",
        ),
    }
