"""The `generate_demos` job through real worker processes: complete episodes in the store and the database,
and a worker killed mid-job neither duplicates nor loses episodes."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Episode, EpisodeStatus, JobStatus
from server.jobs.catalogue import BUILTIN
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.settings import Settings
from sim.episode_reader import EpisodeReader
from tests.conftest import worker_env

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)]

CONFIG = {"task": "reach_t", "split": "train", "seed": 40, "resolution": [64, 48]}


def _submit(db: Database, episodes: int) -> int:
    with db.write() as s:
        return jobs.submit(s, JobCreate(kind="generate_demos", config={**CONFIG, "episodes": episodes}), BUILTIN).id


def _worker(settings: Settings, *extra: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "server.cli", "worker", *extra],
        env=worker_env(settings),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _episodes(db: Database) -> list[Episode]:
    with db.read() as s:
        return list(s.scalars(select(Episode).order_by(Episode.id)).all())


def test_generate_demos_job_leaves_complete_episodes(settings: Settings, db: Database) -> None:
    job_id = _submit(db, 2)
    assert _worker(settings, "--once").wait(timeout=300) == 0
    with db.read() as s:
        job = jobs.get(s, job_id)
    assert job.status is JobStatus.succeeded, job.error
    assert job.result is not None and job.result["episodes"] == 2
    rows = _episodes(db)
    assert [r.status for r in rows] == [EpisodeStatus.complete] * 2
    assert [r.seed for r in rows] == [40, 41]
    for row in rows:
        reader = EpisodeReader(settings.data_dir / row.store_path)
        assert len(reader) == row.frame_count > 0
        assert reader.attrs["success"] == row.success
        assert reader.attrs["seed"] == row.seed


def test_a_killed_worker_neither_duplicates_nor_loses_episodes(settings: Settings, db: Database) -> None:
    job_id = _submit(db, 3)
    victim = _worker(settings)
    deadline = time.monotonic() + 300
    while not any(r.status is EpisodeStatus.complete for r in _episodes(db)):
        assert time.monotonic() < deadline and victim.poll() is None
        time.sleep(0.2)
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=30)
    rescuer = _worker(settings)
    try:
        while True:
            with db.read() as s:
                job = jobs.get(s, job_id)
            if job.status.finished:
                break
            assert time.monotonic() < deadline
            time.sleep(0.2)
    finally:
        rescuer.send_signal(signal.SIGTERM)
        rescuer.wait(timeout=60)
    assert job.status is JobStatus.succeeded and job.attempts == 2
    rows = _episodes(db)
    assert len(rows) == 3 and len({r.store_path for r in rows}) == 3
    assert [r.seed for r in rows] == [40, 41, 42]
    assert all(r.status is EpisodeStatus.complete for r in rows)
    for row in rows:
        assert len(EpisodeReader(settings.data_dir / row.store_path)) == row.frame_count
    leftovers = list((settings.data_dir / "episodes").rglob("*.partial"))
    assert leftovers == []


def test_vmc_demos_generate_refuses_what_the_disk_cannot_hold(
    settings: Settings, capsys: pytest.CaptureFixture[str]
) -> None:
    """The command checks free space as the job does, before it records anything."""
    from server.cli.main import main

    common = ["--data-dir", str(settings.data_dir), "--database-url", settings.resolved_database_url]
    args = ["demos", "generate", *common, "--task", "reach_t", "--episodes", "10000", "--resolution", "4096", "4096"]
    assert main(args) == 2
    assert "config.episodes" in capsys.readouterr().err
    assert not (settings.data_dir / "episodes" / "reach_t").exists()


def test_vmc_demos_check_expert_reports_the_expert_on_the_test_configurations(settings: Settings, db: Database) -> None:
    from tests.vmc_in_process import vmc

    ran = vmc(settings, "demos", "check-expert", "--task", "reach_t", "--rollouts", "2", "--seed", "1000")
    assert ran.returncode == 0, ran.stderr
    report = json.loads(ran.stdout)
    assert report["task"] == "reach_t" and report["method"] == "expert" and report["seed"] == 1000
    assert (report["rollouts"], report["successes"], report["failed"]) == (2, 2, [])
    assert report["ci95"][0] < 1.0 == report["ci95"][1]
    gain = report["setpoint_gain"]  # the reach expert's setpoint is fixed to the box: it moves as the box does
    assert gain["states"] > 0 and gain["step_m"] == 0.0005
    assert abs(gain["object_median"] - 1.0) < 0.05 and gain["object_share_over_2"] == 0.0
