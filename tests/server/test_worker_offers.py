"""Workers claim only jobs that need no more than they offer; a job's needs come from its kind and config, are stored
when it is submitted, and a job nobody live offers for waits in the queue, visibly (`GET /workers`)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from pydantic import BaseModel, ConfigDict, ValidationError
from sqlalchemy import select

from server.db.engine import Database
from server.db.models import JobStatus, WorkerProcess
from server.jobs.catalogue import BUILTIN
from server.queue import leases, offers
from server.queue.context import JobContext
from server.queue.kinds import JobCatalogue, JobKind, JobResult
from server.queue.worker import Worker
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.settings import Settings


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    device: str | None = None


class Done(JobResult):
    pass


def train(_config: TrainConfig, _ctx: JobContext) -> Done:
    return Done()


TRAIN = JobKind("tiny_train", TrainConfig, Done, train, "Trains nothing, on the device its config names.")
RENDER = JobKind(
    "tiny_render",
    TrainConfig,
    Done,
    train,
    "Renders nothing, and networks on the device its config names.",
    needs=lambda config: ["render", *TRAIN.needs_of(config)],
)
CATALOGUE = JobCatalogue([*BUILTIN.kinds, TRAIN, RENDER])


def submit(db: Database, kind: str, priority: int = 0, **config: object) -> int:
    with db.write() as s:
        return jobs.submit(s, JobCreate(kind=kind, config=config, priority=priority), CATALOGUE).id


def needs_of(db: Database, job_id: int) -> str:
    with db.read() as s:
        return jobs.get(s, job_id).needs


def claims(db: Database, offered: list[str]) -> list[int]:
    """Every job a worker offering `offered` claims, in order, until none is left for it."""
    out = []
    while (claimed := leases.claim_next(db, "w", 30, offers=offered)) is not None:
        out.append(claimed.id)
    return out


def test_needs_come_from_the_kind_and_the_config() -> None:
    assert TRAIN.needs_of({"device": "cuda"}) == ("gpu",)
    assert TRAIN.needs_of({"device": "cuda:1"}) == ("gpu",)
    assert TRAIN.needs_of({"device": "auto"}) == ()
    assert TRAIN.needs_of({"device": None}) == ()
    assert RENDER.needs_of({}) == ("render",)
    assert BUILTIN.get("generate_demos").needs_of({}) == ("render",)
    assert BUILTIN.get("generate_demos").needs_of({"render": False}) == ()  # no cameras: any worker records it
    assert BUILTIN.get("evaluate_rollouts").needs_of({"evaluation_id": 1, "device": "cuda"}) == ("gpu", "render")
    assert BUILTIN.get("count").needs_of({}) == ()


def test_needs_are_stored_at_submission_and_said_in_the_message(db: Database) -> None:
    gpu = submit(db, "tiny_train", device="cuda")
    anywhere = submit(db, "tiny_train")
    assert needs_of(db, gpu) == "gpu" and needs_of(db, anywhere) == ""
    with db.read() as s:
        assert jobs.get(s, gpu).message == "queued for a worker that offers gpu"
        assert jobs.get(s, anywhere).message == "queued"


def test_a_worker_claims_only_what_it_offers_in_priority_order(db: Database) -> None:
    gpu = submit(db, "tiny_train", device="cuda")
    render = submit(db, "tiny_render")
    both = submit(db, "tiny_render", device="cuda:0")
    plain = submit(db, "count")
    urgent_gpu = submit(db, "tiny_train", priority=5, device="cuda")
    assert claims(db, ["render"]) == [render, plain]
    assert claims(db, ["gpu"]) == [urgent_gpu, gpu]
    assert claims(db, []) == []
    assert claims(db, ["gpu", "render"]) == [both]


def test_a_job_nobody_offers_for_stays_queued_while_others_run(db: Database, settings: Settings) -> None:
    cpu_machine = Worker(settings.model_copy(update={"worker_offers": ["render"]}), db, CATALOGUE)
    gpu_job = submit(db, "tiny_train", device="cuda")
    render_job = submit(db, "tiny_render")
    assert cpu_machine.run_one()
    assert not cpu_machine.run_one()
    with db.read() as s:
        assert jobs.get(s, render_job).status is JobStatus.succeeded
        assert jobs.get(s, render_job).worker_id == cpu_machine.worker_id
        assert jobs.get(s, gpu_job).status is JobStatus.queued


def test_the_local_runner_of_vmc_train_takes_whatever_it_is_handed(db: Database, settings: Settings) -> None:
    runner = Worker(settings.model_copy(update={"worker_offers": []}), db, CATALOGUE, claim_any=True)
    job_id = submit(db, "tiny_train", device="cuda")
    assert runner.run_one(job_id)


def test_offers_are_read_from_the_setting_and_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VMC_WORKER_OFFERS", "render, gpu,render")
    assert Settings().worker_offers == ["gpu", "render"]
    monkeypatch.setenv("VMC_WORKER_OFFERS", "")
    assert Settings().worker_offers == []
    monkeypatch.setenv("VMC_WORKER_OFFERS", "gpus")
    with pytest.raises(ValidationError, match=r"unknown offer.*'gpus'.*gpu and render"):
        Settings()
    monkeypatch.delenv("VMC_WORKER_OFFERS")
    assert Settings().worker_offers is None
    assert offers.within(["render", "gpu"]) == ["", "gpu", "render", "gpu,render"]


def test_without_a_gpu_device_file_a_machine_offers_render(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(offers, "GPU_DEVICE_FILES", ())
    assert offers.detect() == ("render",)
    assert "gpu declared, but this machine has no GPU device" in offers.describe_device(["gpu"])


def test_workers_register_beat_stop_and_show_what_waits(client: TestClient, app_db: Database) -> None:
    settings: Settings = client.app.state.settings  # type: ignore[attr-defined]
    render_only = Worker(settings.model_copy(update={"worker_offers": ["render"]}), app_db, CATALOGUE)
    counter = Worker(settings.model_copy(update={"worker_offers": ["gpu"]}), app_db, CATALOGUE, kinds=["count"])
    render_only.register()
    counter.register()
    gpu_job = submit(app_db, "tiny_train", device="cuda")
    submit(app_db, "tiny_render")
    body = client.get("/api/v1/workers").json()
    assert body["count"] == 2
    by_name = {w["name"]: w for w in body["data"]}
    mine = by_name[render_only.worker_id]
    assert mine["offers"] == ["render"] and mine["state"] == "running" and mine["kinds"] is None
    assert mine["device"].startswith("cpu") and mine["pid"] > 0 and mine["host"]
    assert by_name[counter.worker_id]["kinds"] == ["count"]
    waiting = {(w["kind"], tuple(w["needs"])): w for w in body["waiting"]}
    # the gpu worker claims only `count`: nobody takes the training job
    assert waiting[("tiny_train", ("gpu",))] == {
        "kind": "tiny_train",
        "needs": ["gpu"],
        "queued": 1,
        "oldest_job_id": gpu_job,
        "workers": 0,
    }
    assert waiting[("tiny_render", ("render",))]["workers"] == 1
    assert client.get(f"/api/v1/jobs/{gpu_job}").json()["needs"] == ["gpu"]  # the job says what it waits for

    assert render_only.run_one()  # the render job; it shows as the worker's job while it runs, and is gone after
    render_only.close()
    body = client.get("/api/v1/workers").json()
    assert {w["name"]: w["state"] for w in body["data"]}[render_only.worker_id] == "stopped"
    assert [w["kind"] for w in body["waiting"]] == ["tiny_train"]
    with app_db.read() as s:
        row = s.scalars(select(WorkerProcess).where(WorkerProcess.name == render_only.worker_id)).one()
        assert row.stopped_at is not None
