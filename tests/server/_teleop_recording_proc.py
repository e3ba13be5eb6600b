"""A teleop app that records until it is killed: the crash test of teleop recording.

    python _teleop_recording_proc.py DATA_DIR DATABASE_URL

After each recorded frame it prints `frames N` on its own line.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import ml  # noqa: F401  (keeps Triton out of this process, as in the tests)
from server.db.engine import Database
from server.viser_app.recording import TeleopRecorder, load_tasks
from server.viser_app.teleop import TeleopSession


def main() -> None:
    data_dir, url = Path(sys.argv[1]), sys.argv[2]
    db = Database.from_url(url)
    session = TeleopSession(load_tasks(db), "reach_t", recorder=TeleopRecorder(db, data_dir))
    session.take_control(1)
    session.start_recording(1)
    while True:
        session.jog(1, dp_W=(0.005, 0.0, 0.0))
        session.tick()
        assert session.recorder is not None
        print(f"frames {session.recorder.frame_count}", flush=True)


if __name__ == "__main__":
    main()
