"""train_policy over two processes as a job (torchrun, gloo on the CPU): `vmc train policy` with nproc_per_node 2 and
an image-trained representation records rank 0's metrics, checkpoints and policy on the job and keeps the resolved
config on its row; a representation that does not train on images is refused before anything runs."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Artifact, Job, Metric
from server.settings import Settings
from tests.server.module_demos import settings_with_demos
from tests.vmc_in_process import vmc

pytestmark = pytest.mark.usefixtures("one_thread")

TINY = {  # e2e on 32 x 24 images, a narrow MLP
    "image_size": [32, 24],
    "keypoints": 4,
    "mlp_hidden": 16,
    "held_out_episodes": 1,
    "device": "cpu",
}


@pytest.fixture(scope="module")
def settings(tmp_path_factory: pytest.TempPathFactory) -> Settings:
    """One SQLite database and data folder for the module's jobs, with three short demonstrations."""
    return settings_with_demos(tmp_path_factory.mktemp("distributed_policy_jobs"))


@pytest.fixture
def db(settings: Settings) -> Iterator[Database]:
    database = Database.from_url(settings.resolved_database_url)
    yield database
    database.engine.dispose()


def _flags(config: dict[str, object]) -> list[str]:
    return [a for key, value in config.items() for a in ("--set", f"{key}={json.dumps(value)}")]


def test_two_ranks_train_an_e2e_policy_job_from_the_command_line(settings: Settings, db: Database) -> None:
    ranks = {"nproc_per_node": 2, "batch_size": 4, "checkpoint_every": 3}
    ran = vmc(settings, "train", "policy", "--representation", "e2e", "--steps", "6", *_flags({**TINY, **ranks}))
    line = json.loads(ran.stdout.strip().splitlines()[-1])
    assert ran.returncode == 0, line
    job_id, result = line["job"], line["result"]
    assert result["steps"] == 6 and result["method"] == "e2e/mlp" and result["held_out_loss"] is not None
    assert result["config"]["nproc_per_node"] == 2 and result["config"]["representation"]["kind"] == "e2e"
    with db.read() as s:
        job = s.get(Job, job_id)
        assert job is not None
        stored, device = dict(job.config), job.device
        metrics = s.execute(select(Metric.name, Metric.step).where(Metric.job_id == job_id)).all()
        kinds = {a.kind: a for a in s.scalars(select(Artifact).where(Artifact.job_id == job_id))}
    # The row keeps the resolved config: the launch fields, and the preset's values filled in.
    assert stored["nproc_per_node"] == 2 and stored["batch_size"] == 4 and stored["lr"] is not None
    assert device == "cpu"
    assert {(name, step) for name, step in metrics} >= {("loss", 5), ("lr", 5), ("held_out_loss", 5)}  # rank 0's
    assert kinds["checkpoint"].meta["step"] == 3 and (settings.data_dir / kinds["checkpoint"].path).is_file()
    assert Path(kinds["policy"].path) == Path("jobs") / str(job_id) / "policy.pt"
    assert kinds["policy"].meta["config"]["nproc_per_node"] == 2
    folder = settings.data_dir / "jobs" / str(job_id)
    log = (folder / "log.txt").read_text()
    assert "data-parallel training over 2 ranks" in log and re.search(r"rank 1 on .*, pid \d+, cpu", log)
    assert not list((folder / "ranks").glob("checkpoint_*.pkl"))  # taken over into the job's checkpoints
    assert (folder / "ranks" / "prepared.pkl").is_file()  # the frames, loaded once by the job for both ranks

    # The same run goes on in one process from the two-rank job's checkpoint, at its step, to the same held-out
    # loss (the logged training loss is a mean over the last steps, fewer after a resume).
    again = {**TINY, "batch_size": 4, "checkpoint_every": 3, "resume_job_id": job_id}
    ran = vmc(settings, "train", "policy", "--representation", "e2e", "--steps", "6", *_flags(again))
    resumed = json.loads(ran.stdout.strip().splitlines()[-1])
    assert ran.returncode == 0, resumed
    assert (
        "resumed policy training at step 3"
        in (settings.data_dir / "jobs" / str(resumed["job"]) / "log.txt").read_text()
    )
    assert _metric(db, resumed["job"], "held_out_loss") == pytest.approx(_metric(db, job_id, "held_out_loss"), rel=1e-4)
    ran = vmc(settings, "train", "policy", "--representation", "e2e", "--steps", "8", *_flags(again))
    refused = json.loads(ran.stdout.strip().splitlines()[-1])
    assert ran.returncode != 0 and f"job {job_id} trained another run: steps differ" in refused["message"]


def _metric(db: Database, job_id: int, name: str) -> dict[int, float]:
    with db.read() as s:
        rows = s.execute(select(Metric.step, Metric.value).where(Metric.job_id == job_id, Metric.name == name))
        return {int(step): float(value) for step, value in rows}


def test_a_representation_not_trained_on_images_is_refused_more_than_one_process(settings: Settings) -> None:
    ran = vmc(settings, "train", "policy", "--representation", "gt_2d", "--nproc-per-node", "2")
    assert ran.returncode != 0
    said = ran.stdout + ran.stderr
    assert "gt_2d trains in one process" in said and "(ae, e2e, e2e_resnet34)" in said, said


def test_a_machine_joining_a_policy_run_needs_node_0s_address(settings: Settings) -> None:
    ran = vmc(settings, "train", "policy", "--representation", "e2e", "--node-rank", "1", "--nnodes", "2")
    assert ran.returncode != 0 and "--node-rank needs --master-addr" in ran.stdout + ran.stderr
    ran = vmc(settings, "train", "policy", "--node-rank", "2", "--nnodes", "2", "--master-addr", "10.0.0.1")
    assert ran.returncode != 0 and "--node-rank 2 must lie in 1..1" in ran.stdout + ran.stderr
