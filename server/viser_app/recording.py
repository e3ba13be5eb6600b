"""Teleop recordings: the episode store's writer and the episode's database row, kept in step.

The row is created (status `recording`) when recording starts, so the episode shows in the API and dashboard at
once; save finalizes the store and marks the row `complete` with the operator's success label; discard deletes
both. A crash leaves the `.partial` group and its `recording` row, which start-up recovery turns into a
`recovered` episode holding every frame written (server/startup.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from pydrake.math import RigidTransform

from server.db.engine import Database
from server.db.models import Episode, EpisodeSource, EpisodeSplit, EpisodeStatus
from server.services import episodes, store_paths
from server.services import tasks as task_service
from sim.recorder import EpisodeRecording
from sim.robot import Robot
from sim.simulation import Observation
from sim.task_runtime import ObjectConfig
from sim.tasks import TaskConfig

MAX_RECORDING_S = 600.0  # a forgotten recording stops by itself


class RecordingState(StrEnum):
    idle = "idle"
    recording = "recording"
    stopped = "stopped"  # frames kept, waiting for save or discard


@dataclass(frozen=True)
class TaskChoice:
    """A task the operator can pick: its name, its row (None without a database) and its config."""

    name: str
    task_id: int | None
    config: TaskConfig


def load_tasks(db: Database) -> dict[str, TaskChoice]:
    """The tasks in the database, by name."""
    with db.read() as session:
        rows, _ = task_service.list_tasks(session, 0, 1000)
        return {t.name: TaskChoice(t.name, t.id, TaskConfig.model_validate(t.config)) for t in rows}


@dataclass(frozen=True)
class SavedEpisode:
    episode_id: int
    frame_count: int
    success: bool
    store_path: str


class TeleopRecorder:
    """One recording at a time into `<data>/episodes/<task>/teleop/`; every call comes from the loop thread."""

    def __init__(self, db: Database, data_dir: Path) -> None:
        self.db = db
        self.data_dir = data_dir.resolve()
        self._writer: EpisodeRecording | None = None
        self._episode_id: int | None = None
        self._store_path = ""
        self._started_sim_s = 0.0
        self._last_sim_s = 0.0
        self._wall_started = 0.0
        self.state = RecordingState.idle

    @property
    def frame_count(self) -> int:
        return self._writer.frame_count if self._writer is not None else 0

    @property
    def episode_id(self) -> int | None:
        return self._episode_id

    def start(self, task: TaskChoice, sim: Robot, config: ObjectConfig, seed: int | None) -> int:
        """Create the episode's row and its store; returns the episode id."""
        if self.state is not RecordingState.idle:
            raise RuntimeError("save or discard the current recording first")
        if task.task_id is None:
            raise RuntimeError("recording needs a database task row")
        rel = store_paths.teleop_episode(task.name)
        with self.db.write() as s:
            episode_id = episodes.add_row(
                s,
                task_id=task.task_id,
                source=EpisodeSource.teleop,
                split=EpisodeSplit.train,
                store_path=rel,
                seed=seed,
                **episodes.placement(config),
            ).id
        attrs = {"episode_id": episode_id, "split": "train", "source": "teleop"}
        try:
            final = self.data_dir / rel
            final.parent.mkdir(parents=True, exist_ok=True)
            self._writer = EpisodeRecording(final, sim, config, seed, attrs)
        except BaseException:
            self._delete_row(episode_id)
            raise
        self._episode_id, self._store_path = episode_id, rel
        self._started_sim_s = self._last_sim_s = sim.context.get_time()
        self._wall_started = time.monotonic()
        self.state = RecordingState.recording
        return episode_id

    def append(self, obs: Observation, X_WE_cmd: RigidTransform, width_cmd_m: float) -> None:
        """Write the frame of one step (while recording); stops by itself after MAX_RECORDING_S."""
        if self.state is not RecordingState.recording or self._writer is None:
            return
        self._writer.append(obs, X_WE_cmd, width_cmd_m)
        self._last_sim_s = obs.time_s
        if obs.time_s - self._started_sim_s >= MAX_RECORDING_S:
            self.stop()

    def stop(self) -> None:
        """Stop writing frames; they wait for save or discard."""
        if self.state is RecordingState.recording:
            self.state = RecordingState.stopped

    def save(self, success: bool, extra_attrs: dict[str, Any] | None = None) -> SavedEpisode:
        """Finalize the store and mark the row complete with the operator's label."""
        if self._writer is None or self._episode_id is None:
            raise RuntimeError("nothing is being recorded")
        if self._writer.frame_count == 0:
            raise RuntimeError("no frames recorded yet")
        frames = self._writer.frame_count
        duration = self._last_sim_s - self._started_sim_s
        self._writer.finalize({"success": success, "termination": "operator", **(extra_attrs or {})})
        with self.db.write() as s:
            row = s.get(Episode, self._episode_id)
            assert row is not None
            row.status = EpisodeStatus.complete
            row.success = success
            row.frame_count = frames
            row.duration_s = duration
        saved = SavedEpisode(self._episode_id, frames, success, self._store_path)
        self._clear()
        return saved

    def discard(self) -> None:
        """Delete the store and the row of the current recording (nothing happens when idle)."""
        if self._writer is not None:
            self._writer.abort()
        if self._episode_id is not None:
            self._delete_row(self._episode_id)
        self._clear()

    def _delete_row(self, episode_id: int) -> None:
        with self.db.write() as s:
            row = s.get(Episode, episode_id)
            if row is not None:
                s.delete(row)

    def _clear(self) -> None:
        self._writer, self._episode_id, self._store_path = None, None, ""
        self.state = RecordingState.idle
