"""Typed scenario config: which models, where the cameras are, control and physics rates, task, seed.

Scenario files are YAML; `load_scenario` turns one into a `Scenario` and names the offending field on error.
Lengths in metres, angles in degrees (`_deg`), rates in Hz.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from sim.tasks import TaskConfig, paper_tasks
from sim.yaml_files import problems, read_yaml

Vec3 = tuple[float, float, float]

D415_FOCAL_PX_AT_640 = 615.0  # RealSense D415 colour stream at 640 x 480, roughly
CPU_RESOLUTION = (160, 120)  # camera size of fast runs on a laptop or CI machine (teleop, sim benchmarks)
POLICY_RESOLUTION = (320, 240)  # camera size of the cpu presets' descriptors and visuomotor policies
MIN_IMAGE_SIDE, MAX_IMAGE_SIDE = 16, 4096  # pixels per side of any image the project renders or trains on

ImageSide = Annotated[int, Field(ge=MIN_IMAGE_SIDE, le=MAX_IMAGE_SIDE)]
ImageSize = tuple[ImageSide, ImageSide]  # (width, height) in pixels


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class CameraConfig(_Config):
    """An off-board RGB-D camera looking from `eye_W` at `target_W` (world frame)."""

    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    eye_W: Vec3
    target_W: Vec3
    width: int = Field(default=640, ge=MIN_IMAGE_SIDE, le=MAX_IMAGE_SIDE)
    height: int = Field(default=480, ge=MIN_IMAGE_SIDE, le=MAX_IMAGE_SIDE)
    focal_px: float | None = Field(default=None, gt=0, description="Default: a D415's focal length, scaled.")
    depth_range_m: tuple[float, float] = (0.1, 3.0)

    @property
    def focal(self) -> float:
        """Focal length in pixels (fx = fy)."""
        return self.focal_px if self.focal_px is not None else D415_FOCAL_PX_AT_640 * self.width / 640.0


class ControllerConfig(_Config):
    """Differential IK and the clamps applied to every command (teleop and policies alike)."""

    control_rate_hz: float = Field(default=10.0, gt=0, le=1000, description="Rate of actions (and recording).")
    ik_rate_hz: float = Field(default=100.0, gt=0, le=2000, description="Rate of the differential IK integrator.")
    max_step_translation_m: float = Field(default=0.02, gt=0, description="Per-action translation limit.")
    max_step_rotation_deg: float = Field(default=4.0, gt=0, description="Per-action rotation limit.")
    workspace_min_W: Vec3 = (0.25, -0.45, 0.0)
    workspace_max_W: Vec3 = (0.95, 0.45, 0.6)
    gripper_min_width_m: float = Field(default=0.0, ge=0)
    gripper_max_width_m: float = Field(default=0.11, le=0.11)
    joint_speed_fraction: float = Field(default=1.0, gt=0, le=1.0, description="Fraction of the iiwa's limits.")
    setpoint_ramp: bool | None = Field(
        default=None,
        description="Move the tracked setpoint from the previous command to the new one over one control period, "
        "at the IK rate, as a real arm's trajectory interpolator does (constant hand speed, objects move with the "
        "hand). False applies each command as a step, which the hand executes as a ~30 ms burst. None: the task "
        "decides (`Scenario.ramps_setpoints`).",
    )


class Scenario(_Config):
    """Everything the station builder needs."""

    task: TaskConfig
    cameras: list[CameraConfig] = Field(default_factory=lambda: default_cameras())
    render: bool = Field(default=True, description="False builds no cameras (fast rollouts without images).")
    render_labels: bool = Field(
        default=True, description="Render the label images too (ground truth for object masks); rollouts do not."
    )
    controller: ControllerConfig = ControllerConfig()
    physics_step_s: float = Field(default=0.002, gt=0, le=0.01)
    object_nominal_W: Vec3 = Field(default=(0.6, 0.0, 0.0), description="Table point of configuration (0, 0).")
    q0_deg: tuple[float, float, float, float, float, float, float] = (0.0, 40.0, 0.0, -80.0, 0.0, 60.0, 0.0)
    initial_gripper_width_m: float = Field(default=0.05, ge=0, le=0.11)
    seed: int = Field(default=0, ge=0, le=2**63 - 1)
    calibration_board: bool = Field(
        default=False,
        description="Put the ChArUco calibration board on the hand (`vmc calibrate cameras`; visual only).",
    )

    @model_validator(mode="after")
    def _unique_cameras(self) -> Scenario:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        return self

    @property
    def ramps_setpoints(self) -> bool:
        """Whether commands are tracked as ramps: as `controller.setpoint_ramp` says, else for the push tasks only.

        Measured on the same seeds (docs/results/2026-12-18-push-tasks-imitable.md): with ramps a gt_3d LSTM
        pushes the box across 90 % of the time where bursts struck it and it slid on, while a reach_tr gt_3d
        MLP fell from 30/30 to 23/30, so the reach tasks keep step commands until that is understood.
        """
        if self.controller.setpoint_ramp is not None:
            return self.controller.setpoint_ramp
        return self.task.kind in ("push_box", "push_plate")

    def with_resolution(self, width: int, height: int) -> Scenario:
        """The same scenario with every camera at `width` x `height` (focal length scaled with width).

        Validated again (not `model_copy`, which checks nothing), so a size outside 16..4096 is refused here."""
        cams = [CameraConfig.model_validate({**c.model_dump(), "width": width, "height": height}) for c in self.cameras]
        return self.model_copy(update={"cameras": cams})


def default_cameras(width: int = 640, height: int = 480) -> list[CameraConfig]:
    """Two cameras on either side of the table, looking down at the workspace with overlapping views."""
    target = (0.6, 0.0, 0.0)
    return [
        CameraConfig(name="left", eye_W=(0.98, 0.38, 0.5), target_W=target, width=width, height=height),
        CameraConfig(name="right", eye_W=(0.98, -0.38, 0.5), target_W=target, width=width, height=height),
    ]


def scenario_for_task(name: str, **overrides: Any) -> Scenario:
    """The default scenario of one of the paper's tasks (`reach_t`, `reach_tr`, `push_box`, `push_plate`)."""
    tasks = paper_tasks()
    if name not in tasks:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(tasks)}")
    return Scenario(task=tasks[name][0], **overrides)


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file and the field."""


def parse_scenario(data: Any, source: str = "<scenario>") -> Scenario:
    """Validate a parsed YAML/JSON document as a `Scenario`; a `task:` given as a name uses that paper task."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    data = dict(data)
    if isinstance(data.get("task"), str):
        name = data["task"]
        tasks = paper_tasks()
        if name not in tasks:
            raise ScenarioError(f"{source}: task: unknown task {name!r}; known: {', '.join(tasks)}")
        data["task"] = tasks[name][0].model_dump()
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(f"{source}: {problems(exc)}") from exc


def load_scenario(path: str | Path) -> Scenario:
    """Load a YAML scenario file."""
    path = Path(path)
    return parse_scenario(read_yaml(path, ScenarioError), str(path))


def loads_scenario(text: str) -> Scenario:
    """Parse a YAML scenario given as a string (tests build scenarios inline)."""
    try:
        return parse_scenario(yaml.safe_load(text))
    except yaml.YAMLError as exc:
        raise ScenarioError(f"<scenario>: not valid YAML: {exc}") from exc
