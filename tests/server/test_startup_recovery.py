"""A recording cut short by a crash is recovered at the next start: whole frames kept, row marked `recovered`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Episode, EpisodeSource, EpisodeStatus, Task
from server.settings import Settings
from server.startup import prepare
from sim.episode_reader import EpisodeReader

WRITER = Path(__file__).resolve().parents[1] / "sim" / "_episode_writer_proc.py"


def test_crashed_recording_is_recovered_on_start(settings: Settings, db: Database) -> None:
    store_rel = "episodes/reach_t/ep_crashed.zarr"
    with db.write() as s:
        task = s.scalars(select(Task).where(Task.name == "reach_t")).one()
        s.add(Episode(task_id=task.id, source=EpisodeSource.teleop, store_path=store_rel))
    final = settings.data_dir / store_rel
    final.parent.mkdir(parents=True, exist_ok=True)
    crashed = subprocess.run([sys.executable, str(WRITER), str(final), "--frames", "7"], capture_output=True)
    assert crashed.returncode == 3  # died without finalizing
    assert not final.exists()

    prepare(settings, db)

    with db.read() as s:
        episode = s.scalars(select(Episode).where(Episode.store_path == store_rel)).one()
    assert episode.status is EpisodeStatus.recovered
    assert episode.frame_count == 7
    reader = EpisodeReader(final)
    assert len(reader) == 7
    assert float(reader.frame(6)["time"]) == 6.0
