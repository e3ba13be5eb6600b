"""`vmc robot sim-driver` and the arm client as two processes over UDP multicast, in a private network namespace
(`unshare -n`, loopback only): the client waits for the driver, commands it without a refusal, the simulated arm
moves, `vmc robot jog` moves the hand by what it was asked (and refuses more than a jog may move) and closes and
opens the gripper, and a driver that goes away faults the client; an episode teleoperated and recorded on the real
station, with the simulated cameras in their own process, has each camera's images and no ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from server.db.engine import Database
from server.settings import Settings
from sim.episode_reader import EpisodeReader
from sim.recorder import GROUND_TRUTH
from tests.private_network import run_in_private_network


def test_the_arm_moves_and_jogs_through_the_simulated_driver_over_udp_multicast() -> None:
    ran = run_in_private_network(Path(__file__).with_name("_lcm_link_proc.py"), timeout=180)
    assert ran.returncode == 0, ran.stderr[-3000:]
    report = json.loads(ran.stdout.strip().splitlines()[-1])
    assert report["driver_started"]["status_channel"] == "IIWA_STATUS"
    assert report["holding_commands"] > 0 and report["moving_commands"] > 0
    assert 5.0 < report["joint7_moved_deg"] <= 10.5  # towards the 10 degree target, at half speed
    jog = report["jog"]
    assert isinstance(jog, dict), jog  # `vmc robot jog` failed: its stderr
    moved = np.subtract(jog["after"]["xyz_m"], jog["before"]["xyz_m"])
    np.testing.assert_allclose(moved, [0.05, 0.0, 0.0], atol=0.002)  # measured, through the driver
    assert jog["after"]["rpy_deg"][2] - jog["before"]["rpy_deg"][2] == pytest.approx(5.0, abs=0.2)
    assert jog["error_mm"] < 2.0
    assert report["too_far"]["returncode"] == 2 and "at most 0.1 m" in report["too_far"]["stderr"]
    closed, opened = report["--close"], report["--open"]
    assert isinstance(closed, dict) and isinstance(opened, dict), (closed, opened)  # the gripper jogs' stderr
    assert closed["gripper"]["after_mm"] == pytest.approx(0.0, abs=0.5) and "before" not in closed  # fingers only
    assert opened["gripper"]["after_mm"] == pytest.approx(110.0, abs=0.5)  # the WSG 50's stroke, measured
    assert report["driver_stopped"]["aborted"] is None  # no command the driver would refuse
    assert report["fault"] is not None and "ms old" in report["fault"]
    bench = report["bench"]
    assert isinstance(bench, dict), bench  # `vmc bench robot --sim-driver` failed: its stderr
    assert bench["arm_status"]["hz"] > 0 and bench["gripper_status"]["hz"] > 0
    assert bench["command_to_status"]["commands"] > 0 and bench["control_loop"]["steps"] == 5


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # the database is not what is tested
def test_an_episode_is_teleoperated_and_recorded_through_the_simulated_drivers_and_cameras_over_udp(
    settings: Settings, db: Database
) -> None:
    script = Path(__file__).with_name("_lcm_recording_proc.py")
    ran = run_in_private_network(script, settings.data_dir, settings.resolved_database_url, timeout=300)
    assert ran.returncode == 0, ran.stderr[-3000:]
    report = json.loads(ran.stdout.strip().splitlines()[-1])
    assert report["driver_started"]["cameras"] is True and report["fault"] is None
    assert report["driver_stopped"]["aborted"] is None  # nothing the driver would refuse
    assert any(m.startswith("saved episode") for m in report["messages"]), report["messages"]
    (store,) = (settings.data_dir / "episodes").rglob("*.zarr")
    reader = EpisodeReader(store)
    frames = len(reader)
    x = reader.array("X_WE")[:, 0, 3]
    assert frames >= 8 and x[-1] - x[0] > 0.05  # the hand went along x, measured through the driver
    for name in ("left", "right"):
        rgb, depth = reader.array(f"cameras/{name}/rgb"), reader.array(f"cameras/{name}/depth_mm")
        assert rgb.shape == (frames, 60, 80, 3) and (depth > 0).mean() > 0.9
        assert np.abs(np.diff(rgb.astype(np.int16), axis=0)).max() > 0  # the images follow the moving arm
    keys = reader.keys()
    assert keys and not any(k.startswith(GROUND_TRUTH) for k in keys)
