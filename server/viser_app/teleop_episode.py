"""The episode the operator makes in the teleop app: its recording, the pushes of the simulated object, each applied
within one control step, and the task's own judgement of the outcome, saved with the recording. The real robot has
no pushes and no judgement: its object is pushed by hand and its placement is not measured.

Every call comes from the loop thread (`TeleopSession.tick`); the methods return the line shown to the operator.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from server.viser_app.recording import RecordingState, TaskChoice, TeleopRecorder
from sim.disturbances import Push
from sim.objects import object_dimensions
from sim.robot import Robot
from sim.simulation import Observation
from sim.task_runtime import ObjectConfig, judge
from sim.tasks import TaskConfig

DEFAULT_PUSH_N = 3.0  # push strength for tasks without disturbances of their own
PUSH_DURATION_S = 0.1


class TeleopEpisode:
    """The recording (when there is a recorder) and the pushes since the last reset, stepped with the robot."""

    def __init__(self, recorder: TeleopRecorder | None, rng: np.random.Generator) -> None:
        """`rng` draws the push directions: the session's own, so that its seed replays the whole session."""
        self.recorder = recorder
        self._rng = rng
        self._pushes: list[Push] = []
        self._push_next: Push | None = None

    # -- recording ---------------------------------------------------------------------------------------------
    def cannot_start(self) -> str | None:
        """Why a recording cannot start now, or None when it can."""
        if self.recorder is None:
            return "recording is not available here"
        if self.recorder.state is not RecordingState.idle:
            return "save or discard the current recording first"
        return None

    def start(self, task: TaskChoice, robot: Robot, config: ObjectConfig, seed: int | None) -> str:
        """Record every step from now on (after `cannot_start` said None and the station was reset)."""
        assert self.recorder is not None
        episode_id = self.recorder.start(task, robot, config, seed)
        return f"recording episode {episode_id}"

    def stop(self) -> str | None:
        if self.recorder is None or self.recorder.state is not RecordingState.recording:
            return None
        self.recorder.stop()
        return f"stopped after {self.recorder.frame_count} frames: save or discard"

    def save(self, success: bool, robot: Robot, task: TaskConfig, obs: Observation) -> str:
        """Save with the operator's success label and what the simulation knows of the outcome (`obs`: the last)."""
        if self.recorder is None or self.recorder.state is RecordingState.idle:
            return "nothing to save"
        if self.recorder.frame_count == 0:
            return "no frames yet"
        saved = self.recorder.save(success, outcome_attrs(robot, task, obs, self._pushes))
        label = "success" if success else "failure"
        return f"saved episode {saved.episode_id} ({saved.frame_count} frames, {label})"

    def discard(self) -> str:
        if self.recorder is None or self.recorder.state is RecordingState.idle:
            return "nothing to discard"
        episode_id = self.recorder.episode_id
        self.recorder.discard()
        return f"discarded episode {episode_id}"

    def discard_unsaved(self) -> None:
        """Drop a recording not yet saved (the station is about to be reset or rebuilt)."""
        if self.recorder is not None and self.recorder.state is not RecordingState.idle:
            self.recorder.discard()

    # -- each step ---------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the pushes applied so far (the station was reset); one asked for still comes in the next step."""
        self._pushes = []

    def push(self, robot: Robot, task: TaskConfig, time_s: float) -> str:
        """Push the object in the next step, in a random horizontal direction, at the task's disturbance strength."""
        if not robot.simulated:
            return "pushes exist only in the simulation: push the real object by hand"
        disturbances = task.disturbances
        force = disturbances.max_force_n if disturbances.max_force_n > 0 else DEFAULT_PUSH_N
        angle = float(self._rng.uniform(0.0, 2.0 * np.pi))
        self._push_next = Push(
            float(time_s),
            min(PUSH_DURATION_S, robot.control_dt),
            force * np.array([np.cos(angle), np.sin(angle), 0.0]),
        )
        return f"push {force:.1f} N towards {np.rad2deg(angle):.0f} deg"

    def step(self, robot: Robot, obs: Observation) -> None:
        """Record `obs` with the setpoint just commanded (while recording), then advance `robot` one control step,
        pushing the object for the first part of it when a push was asked for."""
        if self.recorder is not None and self.recorder.state is RecordingState.recording:
            self.recorder.append(obs, robot.X_WE_cmd, robot.width_cmd)
        push, self._push_next = self._push_next, None
        if push is None:
            robot.advance()
            return
        self._pushes.append(push)
        robot.set_object_wrench(push.wrench_W())
        robot.advance(push.duration_s)
        robot.set_object_wrench(np.zeros(6))
        rest = robot.control_dt - push.duration_s
        if rest > 1e-9:
            robot.advance(rest)


def outcome_attrs(robot: Robot, task: TaskConfig, obs: Observation, pushes: list[Push]) -> dict[str, Any]:
    """What the simulation knows of the outcome (the task's own judgement, the pushes); the real robot: none."""
    if not robot.simulated:
        return {}
    height = object_dimensions(task.object)[2]
    outcome = judge(task, robot.scenario.object_nominal_W, obs.X_WE, obs.object_pose(), height)
    return {
        "task_success": outcome.success,
        "translation_error_m": outcome.translation_error_m,
        "rotation_error_deg": outcome.rotation_error_deg,
        "pushes": [{"start_s": p.start_s, "force_W": p.force_W.tolist()} for p in pushes],
    }
