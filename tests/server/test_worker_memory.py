"""A worker's memory: what a finished job freed goes back to the machine, and what a starting job claimed but has
not yet allocated counts as taken for the jobs starting beside it."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict

from server.db.engine import Database
from server.jobs import preflight
from server.jobs.catalogue import BUILTIN
from server.queue import memory
from server.queue.context import JobContext
from server.queue.kinds import JobCatalogue, JobKind, JobResult
from server.queue.worker import Worker
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.settings import Settings

MiB = 1 << 20
GiB = 1 << 30
FRAMES = 1200  # 384 KB each (a 320 x 240 frame of five bytes a pixel): 450 MB in all
SURVIVORS: list[np.ndarray] = []  # what a cache keeps after the job: every 50th frame, scattered through the heap
SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # memory, not SQL


class LoadConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Loaded(JobResult):
    held_bytes: int


def load_frames(_config: LoadConfig, _ctx: JobContext) -> Loaded:
    """Claim memory as a training job's preflight does, hold frames, keep a few, free the rest."""
    memory.claim(FRAMES * 240 * 320 * 5)
    np.ones(16 * MiB, np.uint8)  # a large buffer freed: glibc's mmap threshold rises, frames come from the heap
    frames = [np.ones((240, 320, 5), np.uint8) for _ in range(FRAMES)]
    SURVIVORS.extend(frames[::50])
    held = memory.resident_bytes()
    del frames
    return Loaded(held_bytes=held)


LOAD = JobKind("load_frames", LoadConfig, Loaded, load_frames, "Holds and frees camera frames.")
CATALOGUE = JobCatalogue([*BUILTIN.kinds, LOAD])


@pytest.fixture
def claims(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, str]]:
    """This test's own claims folder (the processes it starts find it through TMPDIR); a machine of 16 GiB with
    10 GiB free, as the kernel would report it."""
    monkeypatch.setattr(memory, "CLAIMS_DIR", tmp_path / memory.CLAIMS_DIR.name)
    monkeypatch.setattr(preflight, "total_memory_bytes", lambda: 16 * GiB)
    monkeypatch.setattr(preflight, "available_memory_bytes", lambda: 10 * GiB)
    yield {**os.environ, "TMPDIR": str(tmp_path)}


CLAIMANT = """
import sys
from server.queue import memory
memory.claim(int(sys.argv[1]))
print("claimed", flush=True)
sys.stdin.readline()
held = b"x" * int(sys.argv[1])  # allocated, and touched
print("allocated", flush=True)
sys.stdin.readline()
"""


def start_claimant(nbytes: int, env: dict[str, str]) -> subprocess.Popen[str]:
    """Another job's process on this machine: it claims `nbytes`, then allocates them when told."""
    proc = subprocess.Popen(
        [sys.executable, "-c", CLAIMANT, str(nbytes)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "claimed"
    return proc


def five_gib() -> list[preflight.Estimate]:
    return [preflight.Estimate("max_episodes", "frames held", 5 * GiB)]  # 7.5 GiB with the margin


@SQLITE
def test_memory_a_finished_job_freed_is_back_to_the_machine_and_its_claim_ends(
    settings: Settings, db: Database, claims: dict[str, str]
) -> None:
    with db.write() as s:
        job_id = jobs.submit(s, JobCreate(kind="load_frames"), CATALOGUE).id
    before = memory.resident_bytes()
    assert Worker(settings, db, CATALOGUE).run_one(job_id)
    with db.read() as s:
        job = jobs.get(s, job_id)
        assert job.status == "succeeded", job.error
        held = Loaded.model_validate(job.result).held_bytes
    after = memory.resident_bytes()
    assert held - before > 400 * MiB  # the job did hold its frames
    assert after - before < 100 * MiB, f"{(after - before) / MiB:.0f} MB still resident after the job"
    assert not list(memory.CLAIMS_DIR.glob("*.json"))  # its claim ended with it
    SURVIVORS.clear()


def test_a_job_starting_counts_what_another_claimed_and_has_not_allocated(claims: dict[str, str]) -> None:
    preflight.require_memory(five_gib())  # 7.5 of the 9.5 GiB free above the reserve
    other = start_claimant(4 * GiB, claims)
    try:
        with pytest.raises(preflight.MemoryBusy, match=r"4\.0 GB of it claimed by jobs starting") as busy:
            preflight.require_memory(five_gib())
        assert busy.value.field == "config.max_episodes"
    finally:
        other.kill()
        other.wait()
    preflight.require_memory(five_gib())  # its process is gone: so is its claim
    assert [p.name for p in memory.CLAIMS_DIR.glob("*.json")] == [f"{os.getpid()}.json"]


def test_a_claim_counts_only_what_its_process_has_not_yet_allocated(claims: dict[str, str]) -> None:
    other = start_claimant(400 * MiB, claims)
    try:
        assert memory.others_unallocated_bytes() == pytest.approx(400 * MiB, abs=20 * MiB)
        assert other.stdin is not None and other.stdout is not None
        other.stdin.write("allocate\n")
        other.stdin.flush()
        assert other.stdout.readline().strip() == "allocated"
        assert memory.others_unallocated_bytes() < 20 * MiB  # taken: the kernel's free memory says so now
    finally:
        other.kill()
        other.wait()


def test_a_claim_older_than_a_job_takes_to_allocate_counts_no_more(
    claims: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    other = start_claimant(400 * MiB, claims)
    try:
        assert memory.others_unallocated_bytes() > 300 * MiB
        monkeypatch.setattr(memory, "CLAIM_TTL_S", 0.0)
        assert memory.others_unallocated_bytes() == 0
    finally:
        other.kill()
        other.wait()
