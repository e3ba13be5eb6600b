"""Turn simulation steps into episode-store frames: what a policy may see, and ground truth kept apart.

`EpisodeRecording` is the one way an episode is written as a station runs it (expert demonstrations, policy
rollouts and teleop): the episode's attributes first, then one frame per control step.

Keys (per frame):
  time, q, gripper_width_m, o_robot (13), X_WE (4x4), X_WE_cmd (4x4), action (7)
  cameras/<name>/rgb (H,W,3 uint8), depth_mm (H,W uint16) when the camera rendered; K (3x3), X_WC (4x4) always
  ground_truth/X_WO (4x4), ground_truth/object_points_W (N,3),
  ground_truth/cameras/<name>/object_points_uv (N,2), ground_truth/cameras/<name>/label (H,W int16; not
  recorded when the scenario renders no labels, as in policy rollouts)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydrake.math import RigidTransform

from sim.commands import action_from_setpoint
from sim.episode_writer import EpisodeWriter
from sim.object_points import object_points_O, project
from sim.robot import Robot
from sim.simulation import Observation
from sim.station import CameraSpec, camera_spec
from sim.task_runtime import ObjectConfig

GROUND_TRUTH = "ground_truth"


def step_frame(
    obs: Observation,
    X_WE_cmd: RigidTransform,
    width_cmd_m: float,
    cameras: list[CameraSpec],
    object_name: str,
) -> dict[str, Any]:
    """The frame recorded for observation `obs` and the (clamped) command issued from it."""
    frame: dict[str, Any] = {
        "time": obs.time_s,
        "q": obs.q,
        "gripper_width_m": obs.gripper_width_m,
        "o_robot": obs.o_robot,
        "X_WE": obs.X_WE.GetAsMatrix4(),
        "X_WE_cmd": X_WE_cmd.GetAsMatrix4(),
        "action": action_from_setpoint(obs.X_WE, X_WE_cmd, width_cmd_m),
    }
    points_W = None
    if obs.X_WO is not None:  # a simulation: its ground truth too (the real robot records none)
        frame[f"{GROUND_TRUTH}/X_WO"] = obs.X_WO.GetAsMatrix4()
        points_W = (obs.X_WO.rotation().matrix() @ object_points_O(object_name).T).T + obs.X_WO.translation()
        frame[f"{GROUND_TRUTH}/object_points_W"] = points_W
    for cam in cameras:  # the geometry and the projected ground truth whether or not the camera rendered
        frame[f"cameras/{cam.name}/K"] = cam.K
        frame[f"cameras/{cam.name}/X_WC"] = cam.X_WC
        if points_W is not None:
            frame[f"{GROUND_TRUTH}/cameras/{cam.name}/object_points_uv"] = project(points_W, cam.K, cam.X_WC)
        images = obs.cameras.get(cam.name)
        if images is None:
            continue
        frame[f"cameras/{cam.name}/rgb"] = images.rgb
        frame[f"cameras/{cam.name}/depth_mm"] = images.depth_mm
        if images.label is not None:
            frame[f"{GROUND_TRUTH}/cameras/{cam.name}/label"] = images.label
    return frame


def camera_attrs(cameras: list[CameraSpec], label_object: int, label_robot: tuple[int, ...]) -> dict[str, Any]:
    """Episode attributes describing the cameras and the label values of the object and the robot."""
    return {
        "cameras": {c.name: {"width": c.width, "height": c.height} for c in cameras},
        "labels": {"object": label_object, "robot": list(label_robot)},
    }


class EpisodeRecording:
    """One episode written as `sim` runs it from `config`: its attributes (the task, the configuration and its seed,
    the control rate, the cameras and label values, then `attrs`), then a frame per control step."""

    def __init__(
        self, path: Path, sim: Robot, config: ObjectConfig, seed: int | None, attrs: dict[str, Any] | None = None
    ) -> None:
        task = sim.scenario.task
        # A simulation knows its cameras exactly whether or not it renders them: gt_2d trains on either recording.
        cameras = sim.cameras or ([camera_spec(c) for c in sim.scenario.cameras] if sim.simulated else [])
        meta = {
            "task": task.kind,
            "object_config": config.as_dict(),
            "seed": seed,
            "control_rate_hz": sim.scenario.controller.control_rate_hz,
            **camera_attrs(cameras, sim.station.label_object, sim.station.label_robot),
            **(attrs or {}),
        }
        self._writer = EpisodeWriter.create(path, meta)
        self._cameras = cameras
        self._object = task.object

    @property
    def frame_count(self) -> int:
        return self._writer.frame_count

    def append(
        self, obs: Observation, X_WE_cmd: RigidTransform, width_cmd_m: float, extras: dict[str, Any] | None = None
    ) -> None:
        """The frame of observation `obs` and the (clamped) command issued from it, with `extras` (a policy's
        keypoints, say)."""
        self._writer.append({**step_frame(obs, X_WE_cmd, width_cmd_m, self._cameras, self._object), **(extras or {})})

    def finalize(self, attrs: dict[str, Any]) -> Path:
        """Complete the episode with its outcome's attributes; returns its final path."""
        return self._writer.finalize(attrs)

    def abort(self) -> None:
        """Delete what was written (an episode cut short by an error, or discarded)."""
        self._writer.abort()
