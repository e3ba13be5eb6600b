"""Real-time teleoperation: a robot (the simulated station, or the real one over LCM: `sim.robot.Robot`) stepped at
the control rate toward the operator's target, through the clamps.

Threads: GUI callbacks (viser's pool) call the command methods, which only change the operator's target under a
lock or queue work for the loop; the loop thread alone touches the simulation (`tick`). Safety:

- every setpoint goes through the robot's `command_setpoint`, the clamps policies use (workspace box, 2 cm and
  4 degrees per step, gripper stroke); the target itself stays inside the workspace and within `MAX_LEAD_M` of
  the setpoint, so a burst of key presses cannot store up a long move;
- one client controls at a time (`take_control`); commands from others are refused;
- when the controller disconnects, or sends nothing for `hold_after_s`, the arm holds still where it is.

The episode being made (its recording, pushes and outcome) is `TeleopEpisode` (teleop_episode.py); what each step
publishes is `Snapshot` (teleop_snapshot.py).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from server.viser_app.drake_geometry import body_poses
from server.viser_app.process import ROBOT_FAULT, ROBOT_REARMED
from server.viser_app.recording import RecordingState, TaskChoice, TeleopRecorder
from server.viser_app.teleop_episode import TeleopEpisode
from server.viser_app.teleop_snapshot import Snapshot
from sim.lcm.iiwa_arm import ArmFault
from sim.robot import Robot
from sim.scenario import CPU_RESOLUTION, Scenario
from sim.simulation import Observation, StationSim
from sim.task_runtime import ObjectConfig, configurations

log = logging.getLogger("vmc.teleop")

MAX_LEAD_M = 0.10  # the target never runs further than this ahead of the setpoint


def teleop_scenario(task: TaskChoice, resolution: tuple[int, int] = CPU_RESOLUTION) -> Scenario:
    """The scenario the teleop app simulates for `task`: both cameras at `resolution`."""
    return Scenario(task=task.config, render=True).with_resolution(*resolution)


class TeleopSession:
    """The operator's target and the simulation it drives; `tick` is one control step."""

    def __init__(
        self,
        tasks: dict[str, TaskChoice],
        task: str,
        *,
        recorder: TeleopRecorder | None = None,
        hold_after_s: float = 0.5,
        resolution: tuple[int, int] = CPU_RESOLUTION,
        clock: Callable[[], float] = time.monotonic,
        seed: int = 0,
        make_robot: Callable[[Scenario], Robot] = StationSim,
    ) -> None:
        """`make_robot` builds what the session drives from the task's scenario (default: the simulation)."""
        if task not in tasks:
            raise ValueError(f"unknown task {task!r}; known: {', '.join(tasks)}")
        self.tasks = tasks
        self.hold_after_s = hold_after_s
        self.resolution = resolution
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._pending: list[Callable[[], str | None]] = []
        self._command_times: list[float] = []
        self.controller_id: int | None = None
        self._last_command_s = -np.inf
        self._holding = True
        self._target_version = 0
        self._target_source: int | None = None
        self._geometry_version = 0
        self._episode = TeleopEpisode(recorder, self._rng)
        self.task = tasks[task]
        self._make_robot = make_robot
        self.sim: Robot = make_robot(teleop_scenario(self.task, resolution))
        self.object_config = ObjectConfig(0.0, 0.0, 0.0)
        self.config_seed: int | None = None
        self._obs = self._reset_sim(self._sample_config())

    @property
    def recorder(self) -> TeleopRecorder | None:
        """What records the operator's episodes (None: recording is not available here)."""
        return self._episode.recorder

    # -- commands (any thread) -------------------------------------------------------------------------------
    def take_control(self, client_id: int) -> None:
        """Make `client_id` the one client whose commands move the arm."""
        with self._lock:
            if self.controller_id != client_id:
                self.controller_id = client_id
                self._last_command_s = -np.inf  # holds until the new controller sends something

    def release(self, client_id: int) -> None:
        """Forget `client_id` (it disconnected); if it was the controller, the arm holds still."""
        with self._lock:
            if self.controller_id == client_id:
                self.controller_id = None

    def is_controller(self, client_id: int) -> bool:
        with self._lock:
            return self.controller_id == client_id

    def _accepts(self, client_id: int) -> bool:
        return self.controller_id is not None and client_id == self.controller_id

    def _commanded(self) -> None:
        self._last_command_s = self._clock()
        self._command_times.append(time.perf_counter())

    def jog(self, client_id: int, dp_W: tuple[float, float, float] = (0.0, 0.0, 0.0), dyaw_deg: float = 0.0) -> bool:
        """Move the target by `dp_W` (world frame, metres) and turn it by `dyaw_deg` about world z."""
        with self._lock:
            if not self._accepts(client_id):
                return False
            R = RotationMatrix.MakeZRotation(np.deg2rad(dyaw_deg)) @ self._target.rotation()
            self._set_target(RigidTransform(R, self._target.translation() + np.asarray(dp_W, float)), None)
            return True

    def set_target(self, client_id: int, X_WE_target: RigidTransform) -> bool:
        """Set the target pose directly (the gizmo)."""
        with self._lock:
            if not self._accepts(client_id):
                return False
            self._set_target(X_WE_target, client_id)
            return True

    def set_gripper(self, client_id: int, width_m: float) -> bool:
        """Set the gripper's target width (clamped to its stroke when applied)."""
        with self._lock:
            if not self._accepts(client_id):
                return False
            self._width_target = float(width_m)
            self._commanded()
            return True

    def nudge_gripper(self, client_id: int, dwidth_m: float) -> bool:
        with self._lock:
            if not self._accepts(client_id):
                return False
            limits = self.sim.scenario.controller
            self._width_target = float(
                np.clip(self._width_target + dwidth_m, limits.gripper_min_width_m, limits.gripper_max_width_m)
            )
            self._commanded()
            return True

    def _set_target(self, X: RigidTransform, source: int | None) -> None:
        limits = self.sim.scenario.controller
        p = np.clip(X.translation(), limits.workspace_min_W, limits.workspace_max_W)
        lead = p - self._X_cmd.translation()
        if np.linalg.norm(lead) > MAX_LEAD_M:
            p = self._X_cmd.translation() + lead * (MAX_LEAD_M / np.linalg.norm(lead))
        self._target = RigidTransform(X.rotation(), p)
        if source is None or not np.allclose(p, X.translation()):
            source = None  # moved for another reason than the gizmo: every gizmo follows
        self._target_source = source
        self._target_version += 1
        self._commanded()

    def _queue(self, client_id: int, action: Callable[[], str | None]) -> bool:
        with self._lock:
            if not self._accepts(client_id):
                return False
            self._pending.append(action)
            self._commanded()
            return True

    def reset(self, client_id: int, config: ObjectConfig | None = None) -> bool:
        """Reset the arm home and the object to `config` (None: sampled from the task's train distribution)."""
        return self._queue(client_id, lambda: self._do_reset(config))

    def select_task(self, client_id: int, name: str) -> bool:
        """Switch to another task (rebuilds the station); an unsaved recording is discarded."""
        if name not in self.tasks:
            return False
        return self._queue(client_id, lambda: self._do_select_task(name))

    def push(self, client_id: int) -> bool:
        """Push the object once, in a random horizontal direction, at the task's disturbance strength."""
        return self._queue(client_id, self._do_push)

    def start_recording(self, client_id: int) -> bool:
        """Reset to the current configuration and record every step from there."""
        return self._queue(client_id, self._do_start_recording)

    def rerecord(self, client_id: int) -> bool:
        """Discard the unsaved recording, reset to the same configuration, record again."""
        return self._queue(client_id, self._do_rerecord)

    def stop_recording(self, client_id: int) -> bool:
        return self._queue(client_id, self._episode.stop)

    def save_recording(self, client_id: int, success: bool) -> bool:
        """Save the recording with the operator's success label (it appears in the API at once)."""
        return self._queue(client_id, lambda: self._episode.save(success, self.sim, self.task.config, self._obs))

    def discard_recording(self, client_id: int) -> bool:
        return self._queue(client_id, self._episode.discard)

    def rearm(self, client_id: int) -> bool:
        """Clear the real robot's fault (its statuses fresh again); the arm holds where it is."""
        return self._queue(client_id, self._do_rearm)

    # -- the loop's work -------------------------------------------------------------------------------------
    def _sample_config(self) -> ObjectConfig:
        if not self.sim.simulated:  # the operator places the real object; its placement is not measured
            self.config_seed = None
            return ObjectConfig(0.0, 0.0, 0.0)
        self.config_seed = int(self._rng.integers(0, 2**31 - 1))
        return configurations(self.task.config, "train", self.config_seed, 1)[0]

    def _reset_sim(self, config: ObjectConfig) -> Observation:
        self.sim.reset(config)
        self.object_config = config
        X = self.sim.hand_pose()
        with self._lock:
            self._X_cmd = X
            self._target = X
            self._width_target = self.sim.width_cmd
            self._target_source = None
            self._target_version += 1
            self._holding = True
        self._episode.reset()
        self._X_hold, self._width_hold = X, self.sim.width_cmd
        return self.sim.observe(render=True)

    def _do_reset(self, config: ObjectConfig | None) -> str:
        self._episode.discard_unsaved()
        if config is None:
            config = self._sample_config()
        else:
            self.config_seed = None
        self._obs = self._reset_sim(config)
        return f"reset to x {config.x:+.3f} m, y {config.y:+.3f} m, yaw {config.yaw_deg:+.1f} deg"

    def _do_select_task(self, name: str) -> str:
        self._episode.discard_unsaved()
        self.sim.close()
        self.task = self.tasks[name]
        self.sim = self._make_robot(teleop_scenario(self.task, self.resolution))
        self._geometry_version += 1
        self._obs = self._reset_sim(self._sample_config())
        return f"task {name}"

    def _do_push(self) -> str:
        return self._episode.push(self.sim, self.task.config, self._obs.time_s)

    def _do_start_recording(self) -> str:
        refusal = self._episode.cannot_start()
        if refusal is not None:
            return refusal
        self._obs = self._reset_sim(self.object_config)
        return self._episode.start(self.task, self.sim, self.object_config, self.config_seed)

    def _do_rerecord(self) -> str:
        self._episode.discard_unsaved()
        return self._do_start_recording()

    def _do_rearm(self) -> str:
        if self.sim.fault is None:
            return "nothing to re-arm"
        self.sim.rearm()  # ArmFault, shown as the command's error, when the robot still cannot be commanded
        self._obs = self.sim.observe(render=True)  # the next step records this, not what was seen while faulted
        X = self.sim.hand_pose()
        with self._lock:
            self._X_cmd, self._target, self._width_target = X, X, self.sim.width_cmd
            self._target_source = None
            self._target_version += 1
            self._holding = True
        self._X_hold, self._width_hold = X, self.sim.width_cmd
        log.info(ROBOT_REARMED)
        return "re-armed"

    def tick(self) -> Snapshot:
        """One control step: apply queued work, command the (clamped) setpoint, simulate, render, record."""
        with self._lock:
            pending, self._pending = self._pending, []
        messages = []
        for action in pending:
            try:
                message = action()
            except Exception as exc:  # an error in one command must not stop the loop
                log.exception("teleop command failed")
                message = f"error: {exc}"
            if message:
                messages.append(message)
        with self._lock:
            now = self._clock()
            fresh = self.controller_id is not None and now - self._last_command_s <= self.hold_after_s
            if not fresh and not self._holding:
                # Stale or no controller: stop where the hand is now, and bring the target (and gizmos) there.
                self._X_hold, self._width_hold = self.sim.hand_pose(), self.sim.gripper_width()
                self._target, self._width_target = self._X_hold, self._width_hold
                self._target_source = None
                self._target_version += 1
            self._holding = not fresh
            X_goal, width_goal = (
                (self._X_hold, self._width_hold) if self._holding else (self._target, self._width_target)
            )
            command_times, self._command_times = self._command_times, []
        faulted = self.sim.fault is not None
        clamped = self._command(X_goal, width_goal, messages)
        self._obs = self.sim.observe(render=True)
        seen = any(m.startswith("robot fault") for m in messages)
        if not faulted and not seen and self.sim.fault is not None:  # a camera stopped: seen when observing
            log.error("%s%s", ROBOT_FAULT, self.sim.fault)
            messages.append(f"robot fault: {self.sim.fault}: re-arm when it is safe")
        return self._snapshot(clamped, messages, command_times)

    def _command(self, X_goal: RigidTransform, width_goal: float, messages: list[str]) -> bool:
        """Command the setpoint, record the step, advance; while the robot is faulted, nothing is commanded (the
        drivers hold the last command) and nothing is recorded."""
        if self.sim.fault is not None:
            return False
        try:
            clamped = self.sim.command_setpoint(X_goal, width_goal)
            with self._lock:
                self._X_cmd = self.sim.X_WE_cmd
            self._episode.step(self.sim, self._obs)
        except ArmFault as fault:
            log.error("%s%s", ROBOT_FAULT, fault)  # `vmc serve` follows this line for /api/v1/health
            messages.append(f"robot fault: {fault}: re-arm when it is safe")
            return False
        return clamped

    def _snapshot(self, clamped: bool, messages: list[str], command_times: list[float]) -> Snapshot:
        obs = self._obs
        recorder = self.recorder
        with self._lock:
            target, version, source = self._target, self._target_version, self._target_source
            width_target, holding, controller = self._width_target, self._holding, self.controller_id
        return Snapshot(
            task=self.task.name,
            time_s=obs.time_s,
            X_WE=np.asarray(obs.X_WE.GetAsMatrix4(), float),
            X_WE_target=np.asarray(target.GetAsMatrix4(), float),
            target_version=version,
            target_source=source,
            gripper_width_m=obs.gripper_width_m,
            gripper_target_m=width_target,
            body_poses=body_poses(self.sim),
            images={name: frame.rgb for name, frame in obs.cameras.items()},
            holding=holding,
            clamped=clamped,
            controller_id=controller,
            object_config=self.object_config,
            recording=recorder.state if recorder is not None else RecordingState.idle,
            recording_episode_id=recorder.episode_id if recorder is not None else None,
            recorded_frames=recorder.frame_count if recorder is not None else 0,
            messages=messages,
            command_times=command_times,
            geometry_version=self._geometry_version,
            fault=self.sim.fault,
        )

    def close(self) -> None:
        """Stop simulating. An unsaved recording stays a partial episode, which the next start recovers."""
        self.sim.close()
