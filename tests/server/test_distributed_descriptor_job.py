"""train_descriptors over two processes as a job (torchrun, gloo on the CPU): `vmc train descriptors --nproc-per-node
2` records rank 0's metrics, checkpoints and model on the job; a rank killed mid-run fails the job naming it instead
of hanging; a worker shutting down gets a checkpoint at the step the ranks stopped at and gives the job back."""

from __future__ import annotations

import json
import os
import pickle
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Artifact, Job, JobStatus, Metric
from server.jobs.catalogue import BUILTIN
from server.queue.worker import Worker
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.settings import Settings
from tests.conftest import worker_env
from tests.server.module_demos import settings_with_demos
from tests.vmc_in_process import vmc

pytestmark = pytest.mark.usefixtures("one_thread")  # the runs compared sum in the same order

TINY = {
    "image_size": [40, 30],
    "backbone": "resnet18",
    "output_stride": 32,
    "pretrained": "none",
    "matches_per_pair": 100,
    "non_matches_per_match": 20,
    "held_out_episodes": 1,
    "eval_pairs": 2,
    "eval_pixels_per_pair": 20,
    "device": "cpu",
}
NO_HANG_S = 120.0  # far more than torchrun needs to notice a dead rank and stop the other


@pytest.fixture(scope="module")
def settings(tmp_path_factory: pytest.TempPathFactory) -> Settings:
    """One SQLite database and data folder for the module's jobs, with three short demonstrations."""
    return settings_with_demos(tmp_path_factory.mktemp("distributed_jobs"))


@pytest.fixture
def db(settings: Settings) -> Iterator[Database]:
    database = Database.from_url(settings.resolved_database_url)
    yield database
    database.engine.dispose()


def _job(db: Database, job_id: int) -> Job:
    with db.read() as s:
        job = s.get(Job, job_id)
        assert job is not None
        s.expunge(job)
        return job


def _tiny_flags() -> list[str]:
    return [a for key, value in TINY.items() for a in ("--set", f"{key}={json.dumps(value)}")]


def test_two_ranks_train_a_job_from_the_command_line(settings: Settings, db: Database) -> None:
    args = ["--nproc-per-node", "2", "--batch-size", "2", "--steps", "6", "--set", "checkpoint_every=3"]
    ran = vmc(settings, "train", "descriptors", *args, *_tiny_flags())
    line = json.loads(ran.stdout.strip().splitlines()[-1])
    assert ran.returncode == 0, line
    job_id, result = line["job"], line["result"]
    assert result["steps"] == 6 and result["config"]["nproc_per_node"] == 2 and result["quality"]
    with db.read() as s:
        losses = s.scalars(select(Metric.step).where(Metric.job_id == job_id, Metric.name == "loss")).all()
        kinds = {a.kind: a for a in s.scalars(select(Artifact).where(Artifact.job_id == job_id))}
    assert sorted(losses) == list(range(6))  # rank 0's, recorded by the job
    assert kinds["checkpoint"].meta["step"] == 3 and (settings.data_dir / kinds["checkpoint"].path).is_file()
    assert Path(kinds["descriptor_model"].path) == Path("jobs") / str(job_id) / "descriptor_model.pt"
    log = (settings.data_dir / "jobs" / str(job_id) / "log.txt").read_text()
    assert "data-parallel training over 2 ranks" in log and re.search(r"rank 1 on .*, pid \d+, cpu", log)
    assert _job(db, job_id).device == "cpu"
    # The same run goes on in one process from the two-rank job's checkpoint, at its step, with its losses.
    more = ["--set", f"resume_job_id={job_id}"]
    ran = vmc(settings, "train", "descriptors", "--batch-size", "2", "--steps", "6", *more, *_tiny_flags())
    again = json.loads(ran.stdout.strip().splitlines()[-1])
    assert ran.returncode == 0, again
    assert (
        "resumed descriptor training at step 3"
        in (settings.data_dir / "jobs" / str(again["job"]) / "log.txt").read_text()
    )
    assert _losses(db, again["job"]) == pytest.approx({k: v for k, v in _losses(db, job_id).items() if k >= 3})
    ran = vmc(settings, "train", "descriptors", "--batch-size", "2", "--steps", "8", *more, *_tiny_flags())
    assert (
        f"job {job_id} trained another run: steps differ" in json.loads(ran.stdout.strip().splitlines()[-1])["message"]
    )


def _losses(db: Database, job_id: int) -> dict[int, float]:
    with db.read() as s:
        rows = s.execute(select(Metric.step, Metric.value).where(Metric.job_id == job_id, Metric.name == "loss"))
        return {int(step): float(value) for step, value in rows}


def _start(settings: Settings, db: Database, steps: int) -> tuple[int, Worker, threading.Thread]:
    config = {**TINY, "nproc_per_node": 2, "batch_size": 2, "steps": steps, "checkpoint_every": 1000}
    with db.write() as s:
        job_id = jobs.submit(s, JobCreate(kind="train_descriptors", config=config), BUILTIN).id
    worker = Worker(settings, db, BUILTIN, claim_any=True)
    thread = threading.Thread(target=worker.run_one, args=(job_id,), daemon=True)
    thread.start()
    return job_id, worker, thread


def _rank_pid_after_steps(settings: Settings, job_id: int, rank: int, steps: int) -> int:
    """The pid of `rank` once rank 0 has written `steps` steps' metrics."""
    folder = settings.data_dir / "jobs" / str(job_id)
    deadline = time.monotonic() + NO_HANG_S
    while time.monotonic() < deadline:
        log = (folder / "log.txt").read_text() if (folder / "log.txt").exists() else ""
        found = re.search(rf"rank {rank} on [^,]*, pid (\d+)", log)
        events = folder / "ranks" / "events.jsonl"
        taken = events.read_text().count('"metrics"') if events.exists() else 0
        if found and taken >= steps:
            return int(found.group(1))
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} took no {steps} steps in {NO_HANG_S} s")


def test_a_killed_rank_fails_the_job_naming_it_without_a_hang(settings: Settings, db: Database) -> None:
    job_id, worker, thread = _start(settings, db, steps=10_000)
    try:
        os.kill(_rank_pid_after_steps(settings, job_id, rank=1, steps=2), signal.SIGKILL)
        killed = time.monotonic()
        thread.join(NO_HANG_S)
        assert not thread.is_alive(), "the job hangs after its rank 1 was killed"
    finally:
        worker.stop()
        thread.join(NO_HANG_S)
        worker.close()
    job = _job(db, job_id)
    assert job.status is JobStatus.failed
    assert "RankFailedError: rank 1 died from signal SIGKILL" in job.message, job.message
    assert "rank 0 was stopped (SIGTERM)" in job.message and "torchrun.log" in job.message
    assert time.monotonic() - killed < NO_HANG_S


def test_a_worker_shutting_down_checkpoints_the_ranks_and_gives_the_job_back(settings: Settings, db: Database) -> None:
    job_id, worker, thread = _start(settings, db, steps=10_000)
    try:
        _rank_pid_after_steps(settings, job_id, rank=1, steps=3)
        worker.stop()  # what SIGTERM does
        thread.join(NO_HANG_S)
        assert not thread.is_alive()
    finally:
        worker.close()
    assert _job(db, job_id).status is JobStatus.queued
    with db.read() as s:
        checkpoint = s.scalars(select(Artifact).where(Artifact.job_id == job_id, Artifact.kind == "checkpoint")).one()
        taken = s.scalars(select(Metric.step).where(Metric.job_id == job_id, Metric.name == "loss")).all()
    with open(settings.data_dir / checkpoint.path, "rb") as f:
        state_step = pickle.load(f)["state"]["step"]
    assert state_step >= 3 and sorted(taken) == list(range(state_step))  # it stopped where it checkpointed
    assert not list((settings.data_dir / "jobs" / str(job_id) / "ranks").glob("checkpoint_*.pkl"))  # taken over


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def test_a_second_machine_joins_the_run_of_a_job_with_the_node_rank(settings: Settings, db: Database) -> None:
    """Two machines played by one: node 1 joins from `vmc train descriptors --node-rank 1` (no plan: rank 0 sends
    it) while the job runs node 0, each with one process."""
    place = ["--nnodes", "2", "--nproc-per-node", "1", "--master-addr", "127.0.0.1", "--master-port", str(_free_port())]
    joiner = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "train", "descriptors", "--node-rank", "1", *place],
        env=worker_env(settings),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ran = vmc(settings, "train", "descriptors", *place, "--batch-size", "2", "--steps", "4", *_tiny_flags())
        out, err = joiner.communicate(timeout=NO_HANG_S)
    finally:
        joiner.kill()
    line = json.loads(ran.stdout.strip().splitlines()[-1])
    assert ran.returncode == 0, line
    assert joiner.returncode == 0, err
    assert json.loads(out.strip().splitlines()[-1])["status"] == "succeeded"
    log = (settings.data_dir / "jobs" / str(line["job"]) / "log.txt").read_text()
    assert "2 ranks: rank 0 on" in log and "(1 process(es) here of 2 machines)" in log


def test_joining_needs_a_node_rank_among_the_machines_and_node_0s_address(settings: Settings) -> None:
    ran = vmc(settings, "train", "descriptors", "--node-rank", "2", "--nnodes", "2", "--master-addr", "10.0.0.1")
    assert ran.returncode != 0 and "--node-rank 2 must lie in 1..1 (--nnodes 2)" in ran.stderr
    ran = vmc(settings, "train", "descriptors", "--node-rank", "1", "--nnodes", "2")
    assert ran.returncode != 0 and "--node-rank needs --master-addr" in ran.stderr
