"""Teleoperation and recording on the real station over LCM, against the simulated drivers in this process
(`memq://`): the session drives `LcmStation` as it drives the simulation; the recorded episode has the robot's
frames and no ground truth; what only a simulation can do is refused with a message; a fault stops commanding
until re-armed, and `vmc serve` follows it for /api/v1/health."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from server.db.engine import Database
from server.settings import Settings
from server.viser_app.recording import RecordingState, TeleopRecorder, load_tasks
from server.viser_app.teleop import TeleopSession
from sim.episode_reader import EpisodeReader
from sim.lcm import driver_rules as rules
from sim.lcm.station import OUT_OF_SIGHT_M, LcmStation
from sim.recorder import GROUND_TRUTH
from tests.lcm_rig import Rig

pytestmark = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # the robot's path, not SQL

ME = 3


@pytest.fixture
def drivers() -> Rig:
    return Rig(cameras=False)


@pytest.fixture
def session(settings: Settings, db: Database, drivers: Rig) -> Iterator[TeleopSession]:
    recorder = TeleopRecorder(db, settings.data_dir)
    s = TeleopSession(load_tasks(db), "push_plate", recorder=recorder, hold_after_s=60.0, make_robot=drivers.station)
    s.take_control(ME)
    yield s
    s.close()


def test_the_operator_drives_the_real_station_and_records_an_episode_without_ground_truth(
    session: TeleopSession, settings: Settings
) -> None:
    first = session.tick()
    start, drawn_start = first.X_WE[:3, 3], first.body_poses["wsg50/body"][:3, 3]
    assert session.start_recording(ME)
    assert session.tick().recording is RecordingState.recording
    for _ in range(6):
        session.jog(ME, dp_W=(0.01, 0.0, 0.0))
        snapshot = session.tick()
    moved = snapshot.X_WE[:3, 3] - start
    assert moved[0] > 0.04 and np.abs(moved[1:]).max() < 0.005  # measured through the driver
    drawn = snapshot.body_poses
    np.testing.assert_allclose(drawn["wsg50/body"][:3, 3] - drawn_start, moved, atol=0.002)  # drawn as measured
    assert drawn["plate/plate"][2, 3] == OUT_OF_SIGHT_M  # nobody knows where the real plate is
    session.save_recording(ME, success=True)
    snapshot = session.tick()
    saved = next(m for m in snapshot.messages if m.startswith("saved episode"))
    assert "(7 frames, success)" in saved
    (store,) = (settings.data_dir / "episodes").rglob("*.zarr")
    reader = EpisodeReader(store)
    assert len(reader) == 7 and reader.attrs["success"] is True and "task_success" not in reader.attrs
    x = reader.array("X_WE")[:, 0, 3]
    assert x[-1] - x[0] > 0.04
    assert reader.array("q").shape == (7, 7) and reader.array("action").shape == (7, 7)
    recorded = reader.keys()
    assert recorded and not any(name.startswith(GROUND_TRUTH) for name in recorded)


def test_what_only_a_simulation_does_is_refused_with_a_message(session: TeleopSession) -> None:
    session.push(ME)
    assert "pushes exist only in the simulation" in " ".join(session.tick().messages)
    before = session.tick().object_config
    assert before.x == 0.0 and before.y == 0.0  # the real object's placement is not measured


def test_a_stale_status_faults_the_session_until_it_is_rearmed(session: TeleopSession, drivers: Rig) -> None:
    station = session.sim
    assert isinstance(station, LcmStation)
    session.tick()
    assert station.arm.fault is None
    assert drivers.arm_driver is not None
    drivers.arm_driver.stall(0.2)  # a cable pulled for 200 ms
    session.jog(ME, dp_W=(0.01, 0.0, 0.0))
    snapshot = session.tick()
    assert snapshot.fault is not None and "ms old" in snapshot.fault
    assert any(m.startswith("robot fault:") for m in snapshot.messages)
    for _ in range(3):  # nothing is commanded while faulted; the session keeps publishing what it measures
        assert session.tick().fault is not None
    for _ in range(round(0.25 / rules.STATUS_PERIOD_S)):  # the stall ends: statuses again, the fault stays
        drivers.next_cycle()
    assert session.tick().fault is not None
    session.rearm(ME)
    snapshot = session.tick()
    assert snapshot.fault is None and "re-armed" in snapshot.messages
    before = snapshot.X_WE[0, 3]
    for _ in range(3):
        session.jog(ME, dp_W=(0.01, 0.0, 0.0))
        snapshot = session.tick()
    assert snapshot.X_WE[0, 3] - before > 0.015  # commanded again


def test_vmc_serve_follows_the_robot_fault_for_health(settings: Settings) -> None:
    from server.viser_app.process import ROBOT_FAULT, ROBOT_REARMED, ViserProcess

    supervisor = ViserProcess(settings)
    supervisor._on_line(f"2026-12-23 20:00:00,000 ERROR vmc.teleop {ROBOT_FAULT}status 62 ms old: stopped commanding")
    assert supervisor.state.robot_fault == "status 62 ms old: stopped commanding"
    supervisor._on_line(f"2026-12-23 20:00:01,000 INFO vmc.teleop {ROBOT_REARMED}")
    assert supervisor.state.robot_fault is None
