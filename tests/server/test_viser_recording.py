"""Teleop recording: save with a label, discard, re-record, rows in the API at once, frames kept after a crash."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.db.engine import Database
from server.settings import Settings
from server.startup import recover_episodes
from server.viser_app.recording import RecordingState, TeleopRecorder, load_tasks
from server.viser_app.teleop import TeleopSession
from server.viser_app.teleop_snapshot import Snapshot
from sim.episode_reader import EpisodeReader
from sim.task_runtime import ObjectConfig

ME = 7


@pytest.fixture
def session(settings: Settings, db: Database) -> Iterator[TeleopSession]:
    s = TeleopSession(load_tasks(db), "reach_t", recorder=TeleopRecorder(db, settings.data_dir), hold_after_s=60.0)
    s.take_control(ME)
    yield s
    s.close()


@pytest.fixture
def api(settings: Settings, db: Database) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c


def record(session: TeleopSession, steps: int) -> Snapshot:
    """Start recording and drive the hand in +x for `steps` steps (the first one is the reset)."""
    assert session.start_recording(ME)
    snapshot = session.tick()
    assert snapshot.recording is RecordingState.recording, snapshot.messages
    for _ in range(steps - 1):
        session.jog(ME, dp_W=(0.01, 0.0, 0.0))
        snapshot = session.tick()
    return snapshot


def episodes(api: TestClient) -> list[dict[str, object]]:
    body = api.get("/api/v1/episodes").json()
    data: list[dict[str, object]] = body["data"]
    return data


def test_a_saved_recording_is_in_the_api_at_once_with_its_frames_and_label(
    session: TeleopSession, api: TestClient, settings: Settings
) -> None:
    snapshot = record(session, 1)
    (row,) = episodes(api)
    assert row["status"] == "recording" and row["source"] == "teleop" and row["id"] == snapshot.recording_episode_id
    snapshot = record_more(session, 5)
    assert snapshot.recorded_frames == 6
    session.save_recording(ME, success=False)
    snapshot = session.tick()
    assert f"saved episode {row['id']} (6 frames, failure)" in snapshot.messages
    assert snapshot.recording is RecordingState.idle
    (row,) = episodes(api)
    assert row["status"] == "complete" and row["success"] is False and row["frame_count"] == 6
    assert row["duration_s"] == pytest.approx(0.5)
    reader = EpisodeReader(settings.data_dir / str(row["store_path"]))
    assert len(reader) == 6
    assert reader.attrs["source"] == "teleop" and reader.attrs["success"] is False
    assert reader.array("cameras/left/rgb").shape == (6, 120, 160, 3)
    assert reader.array("cameras/right/depth_mm").shape == (6, 120, 160)
    x = reader.array("X_WE")[:, 0, 3]
    assert x[-1] - x[0] > 0.02  # the recorded hand moved as it was driven
    assert reader.array("action").shape == (6, 7)


def record_more(session: TeleopSession, steps: int) -> Snapshot:
    snapshot = session.tick()
    for _ in range(steps - 1):
        session.jog(ME, dp_W=(0.01, 0.0, 0.0))
        snapshot = session.tick()
    return snapshot


def test_stop_then_save_keeps_only_the_frames_before_stop(session: TeleopSession, api: TestClient) -> None:
    record(session, 4)
    session.stop_recording(ME)
    snapshot = session.tick()
    assert snapshot.recording is RecordingState.stopped
    for _ in range(3):
        session.tick()
    session.save_recording(ME, success=True)
    session.tick()
    (row,) = episodes(api)
    assert row["frame_count"] == 4 and row["success"] is True


def test_discard_removes_the_row_and_the_store(session: TeleopSession, api: TestClient, settings: Settings) -> None:
    record(session, 3)
    (row,) = episodes(api)
    session.discard_recording(ME)
    snapshot = session.tick()
    assert f"discarded episode {row['id']}" in snapshot.messages
    assert episodes(api) == []
    folder = (settings.data_dir / str(row["store_path"])).parent
    assert not any(folder.iterdir())


def test_rerecord_resets_the_same_configuration_and_records_afresh(session: TeleopSession, api: TestClient) -> None:
    session.reset(ME, ObjectConfig(0.02, 0.05, 0.0))
    home_x = session.tick().X_WE[0, 3]
    first = record(session, 4)
    assert first.X_WE[0, 3] - home_x > 0.01
    (first_row,) = episodes(api)
    assert session.rerecord(ME)
    second = session.tick()
    assert second.recording is RecordingState.recording and second.recorded_frames == 1
    assert second.object_config == ObjectConfig(0.02, 0.05, 0.0)
    assert second.X_WE[0, 3] == pytest.approx(home_x, abs=0.002)  # back at home
    (row,) = episodes(api)  # the first take is gone, its store too
    assert row["store_path"] != first_row["store_path"] and row["status"] == "recording"
    assert (row["object_x"], row["object_y"]) == (0.02, 0.05)


def test_a_crash_mid_recording_keeps_the_frames_already_recorded(settings: Settings, db: Database) -> None:
    script = Path(__file__).with_name("_teleop_recording_proc.py")
    proc = subprocess.Popen(
        [sys.executable, str(script), str(settings.data_dir), settings.resolved_database_url],
        stdout=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.stdout is not None
    written = 0
    for line in proc.stdout:
        written = int(line.split()[1])
        if written >= 4:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert written >= 4
    (recovered,) = recover_episodes(settings, db)
    with TestClient(create_app(settings)) as api:
        (row,) = episodes(api)
    assert row["status"] == "recovered" and row["store_path"] == recovered
    assert int(str(row["frame_count"])) >= written
    reader = EpisodeReader(settings.data_dir / recovered)
    assert len(reader) == row["frame_count"]
    assert reader.array("cameras/left/rgb").shape[0] == len(reader)
