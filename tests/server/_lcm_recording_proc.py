"""Teleoperation and recording over UDP multicast: `vmc robot sim-driver --cameras` in its own processes, the teleop
session on the real station as `VMC_ROBOT=lcm` builds it (cameras from the calibration file).

    unshare -n bash -c "ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec python _lcm_recording_proc.py \
        DATA_DIR DATABASE_URL"

Run inside a private network namespace (loopback only). Records one episode of the hand jogged along x and prints
one JSON object: the episode's store path and what the session saw.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from server.db.engine import Database
from server.robot_station import robot_factory
from server.settings import Settings
from server.viser_app.recording import TeleopRecorder, load_tasks
from server.viser_app.teleop import TeleopSession
from sim.calibration.calibration_file import write_calibration
from sim.scenario import scenario_for_task
from tests.lcm_rig import calibration_of

URL = "udpm://239.255.76.67:7667?ttl=0"
ME = 1


def main() -> None:
    data_dir, url = Path(sys.argv[1]), sys.argv[2]
    calibration = data_dir / "calibration.yaml"
    write_calibration(calibration, calibration_of(scenario_for_task("push_plate", render=True).with_resolution(80, 60)))
    settings = Settings(data_dir=data_dir, database_url=url, robot="lcm", lcm_url=URL, calibration_file=calibration)
    command = [sys.executable, "-m", "server.cli", "robot", "sim-driver", "--lcm-url", URL, "--cameras"]
    driver = subprocess.Popen([*command, "--resolution", "80x60"], stdout=subprocess.PIPE, text=True)
    assert driver.stdout is not None
    report: dict[str, object] = {"driver_started": json.loads(driver.stdout.readline())}
    db = Database.from_url(url)
    session = None
    try:
        session = _session(db, settings)
        first = session.tick()
        report["start_x"] = float(first.X_WE[0, 3])
        assert session.start_recording(ME)
        session.tick()
        for _ in range(8):
            session.jog(ME, dp_W=(0.01, 0.0, 0.0))
            snapshot = session.tick()
        report["fault"] = snapshot.fault
        session.save_recording(ME, success=True)
        report["messages"] = session.tick().messages
    finally:
        if session is not None:
            session.close()
        driver.terminate()
        report["driver_stopped"] = json.loads(driver.communicate(timeout=30)[0].strip().splitlines()[-1])
    print(json.dumps(report), flush=True)


def _session(db: Database, settings: Settings) -> TeleopSession:
    """The session once the drivers and both cameras are heard (re-armed while the camera process renders its
    first frames)."""
    session = TeleopSession(
        load_tasks(db), "push_plate", recorder=TeleopRecorder(db, settings.data_dir), hold_after_s=60.0,
        make_robot=robot_factory(settings),
    )  # fmt: skip
    session.take_control(ME)
    deadline = time.monotonic() + 60
    while session.tick().fault is not None and time.monotonic() < deadline:
        time.sleep(0.5)
        session.rearm(ME)
    return session


if __name__ == "__main__":
    main()
