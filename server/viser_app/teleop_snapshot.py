"""The teleop loop's output: the `Snapshot` that `TeleopSession.tick` returns for the scene and the panels to draw."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from server.viser_app.recording import RecordingState
from sim.task_runtime import ObjectConfig


@dataclass
class Snapshot:
    """What the loop publishes after each step: enough to draw the scene and the readouts."""

    task: str
    time_s: float
    X_WE: np.ndarray  # (4, 4) measured hand pose
    X_WE_target: np.ndarray  # (4, 4) operator's target
    target_version: int  # bumped when the target moves for another reason than the source's own gizmo
    target_source: int | None  # client whose gizmo set the target last (its gizmo is not moved back)
    gripper_width_m: float
    gripper_target_m: float
    body_poses: dict[str, np.ndarray]
    images: dict[str, np.ndarray]  # camera name -> (H, W, 3) uint8
    holding: bool
    clamped: bool
    controller_id: int | None
    object_config: ObjectConfig
    recording: RecordingState
    recording_episode_id: int | None
    recorded_frames: int
    messages: list[str] = field(default_factory=list)
    command_times: list[float] = field(default_factory=list)  # perf_counter of commands this step applied
    geometry_version: int = 0  # bumped when the task (and so the drawn station) changes
    fault: str | None = None  # why the real robot is not being commanded, until re-armed
