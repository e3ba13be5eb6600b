"""Jobs through the REST API: submit with validated configs, lineage, cancel, metrics, artifacts, download."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from ml.device import cpu_name
from server.db.engine import Database
from server.jobs.catalogue import BUILTIN
from server.queue.worker import Worker
from server.settings import Settings


def _submit(client: TestClient, **body: object) -> dict:
    response = client.post("/api/v1/jobs", json={"kind": "count", **body})
    assert response.status_code == 201, response.text
    return response.json()


def test_job_kinds_are_listed_with_their_config_schema(client: TestClient) -> None:
    kinds = {k["name"]: k for k in client.get("/api/v1/job-kinds").json()}
    assert "steps" in kinds["count"]["config_schema"]["properties"]


def test_submit_stores_the_resolved_config(client: TestClient) -> None:
    job = _submit(client, config={"steps": 4}, priority=5)
    assert job["status"] == "queued" and job["priority"] == 5
    assert job["config"] == {"steps": 4, "step_seconds": 0.0, "checkpoint_every": 1, "fail_at_step": None}
    assert job["device"] is None and job["device_name"] is None  # it runs no network


def test_unknown_kind_and_invalid_config_are_422_naming_the_problem(client: TestClient) -> None:
    response = client.post("/api/v1/jobs", json={"kind": "teleport"})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "kind"]
    assert "unknown job kind 'teleport'" in response.json()["detail"][0]["msg"]
    response = client.post("/api/v1/jobs", json={"kind": "count", "config": {"steps": "many"}})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "config", "steps"]
    response = client.post("/api/v1/jobs", json={"kind": "count", "config": {"stepz": 3}})
    assert response.json()["detail"][0]["loc"] == ["body", "config", "stepz"]
    response = client.post("/api/v1/jobs", json={"kind": "count", "depends_on": [12345]})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "depends_on", "0"]
    response = client.post("/api/v1/jobs", json={"kind": "train_policy", "config": {"device": "tpu"}})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "config", "device"]
    assert "device must be auto, cpu, cuda or cuda:N; got 'tpu'" in response.json()["detail"][0]["msg"]


def test_cancel_queued_then_cancelling_again_is_a_conflict(client: TestClient) -> None:
    parent = _submit(client)
    child = _submit(client, depends_on=[parent["id"]])
    assert child["depends_on"] == [parent["id"]]
    cancelled = client.post(f"/api/v1/jobs/{parent['id']}/cancel").json()
    assert cancelled["status"] == "cancelled"
    assert client.get(f"/api/v1/jobs/{child['id']}").json()["status"] == "failed"
    assert client.post(f"/api/v1/jobs/{parent['id']}/cancel").status_code == 409
    assert client.post("/api/v1/jobs", json={"kind": "count", "depends_on": [parent["id"]]}).status_code == 409
    assert client.post("/api/v1/jobs/987654/cancel").status_code == 404


def test_a_finished_job_has_metrics_artifacts_log_and_downloads(client: TestClient, settings: Settings) -> None:
    db: Database = client.app.state.db  # type: ignore[attr-defined]
    job = _submit(client, config={"steps": 3})
    assert Worker(settings, db, BUILTIN).run_one()
    done = client.get(f"/api/v1/jobs/{job['id']}").json()
    assert done["status"] == "succeeded" and done["progress"] == 1.0
    assert done["result"] == {"counted": 3, "resumed_from": 0}
    metrics = client.get(f"/api/v1/jobs/{job['id']}/metrics", params={"name": "count"}).json()
    assert [(m["step"], m["value"]) for m in metrics["data"]] == [(0, 1.0), (1, 2.0), (2, 3.0)]
    artifacts = client.get(f"/api/v1/jobs/{job['id']}/artifacts").json()["data"]
    assert artifacts and {a["kind"] for a in artifacts} == {"checkpoint"}
    download = client.get(f"/api/v1/artifacts/{artifacts[-1]['id']}/download")
    assert download.status_code == 200 and len(download.content) == artifacts[-1]["size_bytes"]
    assert "started attempt 1" in client.get(f"/api/v1/jobs/{job['id']}/log").text
    listed = client.get("/api/v1/jobs", params={"status": "succeeded", "kind": "count"}).json()
    assert listed["count"] == 1 and listed["data"][0]["id"] == job["id"]


def test_artifact_download_cannot_escape_the_data_folder(client: TestClient, settings: Settings) -> None:
    from server.db.models import Artifact

    db: Database = client.app.state.db  # type: ignore[attr-defined]
    secret = settings.data_dir.parent / "secret.txt"
    secret.write_text("do not serve")
    with db.write() as s:
        for path in ("../secret.txt", str(secret), "jobs/../../secret.txt"):
            s.add(Artifact(kind="log", path=path))
    ids = [a["id"] for a in client.get("/api/v1/jobs/1/artifacts").json().get("data", [])]
    del ids
    for artifact_id in range(1, 4):
        response = client.get(f"/api/v1/artifacts/{artifact_id}/download")
        assert response.status_code == 404, response.text
        assert "do not serve" not in response.text


def test_oversized_body_is_413(client: TestClient, settings: Settings) -> None:
    big = {"name": "big", "kind": "reach_t", "description": "x" * (settings.max_body_bytes + 10)}
    assert client.post("/api/v1/tasks", json=big).status_code == 413


def test_routes_require_the_token_when_set(settings: Settings) -> None:
    from server.api.app import create_app

    secured = settings.model_copy(update={"api_token": "s3cret"})
    with TestClient(create_app(secured)) as c:
        assert c.get("/api/v1/tasks").status_code == 401  # reads too, since the dashboard's token rules
        assert c.get("/api/v1/tasks", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.post("/api/v1/jobs", json={"kind": "count"}).status_code == 401
        wrong = {"Authorization": "Bearer nope"}
        assert c.post("/api/v1/jobs", json={"kind": "count"}, headers=wrong).status_code == 401
        right = {"Authorization": "Bearer s3cret"}
        assert c.post("/api/v1/jobs", json={"kind": "count"}, headers=right).status_code == 201


def _policy_artifact(settings: Settings, db: Database) -> int:
    """A policy artifact as train_policy registers one (the file is not read until a shard rolls it out)."""
    from server.db.models import Artifact

    path = settings.data_dir / "jobs" / "900" / "policy.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"policy bytes")
    with db.write() as s:
        artifact = Artifact(
            kind="policy",
            path="jobs/900/policy.pt",
            size_bytes=12,
            meta={"config": {"task": "reach_tr"}, "method": "m"},
        )
        s.add(artifact)
        s.flush()
        return artifact.id


def _evaluate(client: TestClient, settings: Settings, db: Database, shards: int = 2, **config: object) -> dict:
    config = {
        "policy_artifact_id": _policy_artifact(settings, db),
        "rollouts": 4,
        "shards": shards,
        "record": False,
        **config,
    }
    return _submit(client, kind="evaluate", config=config)


def test_an_evaluate_job_is_succeeded_only_when_its_shards_and_summary_are(
    client: TestClient, settings: Settings
) -> None:
    from server.db.models import JobStatus
    from server.queue import leases

    db: Database = client.app.state.db  # type: ignore[attr-defined]
    job = _evaluate(client, settings, db, device="cpu")
    assert Worker(settings, db, BUILTIN).run_one(job["id"])
    shown = client.get(f"/api/v1/jobs/{job['id']}").json()
    shard_ids, summary_id = shown["result"]["shard_job_ids"], shown["result"]["summary_job_id"]
    # Where it would run its networks, on the row: the config's device and what that is.
    assert shown["device"] == "cpu" and shown["device_name"] == cpu_name() != ""
    # Its own part (the evaluation row, the queued shards) is done; the work it started has not begun.
    assert shown["status"] == "succeeded" and shown["state"] == "queued"
    assert shown["work"]["job_ids"] == [*shard_ids, summary_id] and shown["work"]["summary"] == "0/3 done, 3 queued"
    listed = client.get("/api/v1/jobs", params={"kind": "evaluate"}).json()["data"][0]
    assert listed["state"] == "queued"

    first = leases.claim_next(db, "w", 30.0, job_id=shard_ids[0])
    assert first is not None
    assert client.get(f"/api/v1/jobs/{job['id']}").json()["state"] == "running"
    assert leases.finish(db, first.id, "w", JobStatus.succeeded, result={})
    running = client.get(f"/api/v1/jobs/{job['id']}").json()
    assert running["state"] == "running" and running["work"]["summary"] == "1/3 done, 2 queued"
    lineage = client.get(f"/api/v1/jobs/{job['id']}/lineage").json()
    assert next(n for n in lineage["nodes"] if n["id"] == job["id"])["state"] == "running"

    for child in (shard_ids[1], summary_id):
        claimed = leases.claim_next(db, "w", 30.0, job_id=child)
        assert claimed is not None and leases.finish(db, claimed.id, "w", JobStatus.succeeded, result={})
    done = client.get(f"/api/v1/jobs/{job['id']}").json()
    assert done["state"] == "succeeded" and done["work"]["progress"] == 1.0


def test_a_worker_whose_device_this_machine_lacks_fails_the_job_before_any_work_naming_it(
    client: TestClient, settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sqlalchemy import func, select

    from server.db.models import Evaluation, Job

    db: Database = client.app.state.db  # type: ignore[attr-defined]
    job = _evaluate(client, settings, db)  # no device of its own: the worker's setting
    monkeypatch.setenv("VMC_DEVICE", "cuda:99")  # spelt right, so the worker starts; not on any machine here
    assert Worker(settings.model_copy(update={"device": "cuda:99"}), db, BUILTIN).run_one(job["id"])
    shown = client.get(f"/api/v1/jobs/{job['id']}").json()
    assert shown["status"] == "failed" and shown["device"] is None
    assert "VMC_DEVICE: device 'cuda:99' is not available here" in shown["message"]
    with db.read() as s:
        assert s.scalar(select(func.count()).select_from(Evaluation)) == 0
        assert s.scalar(select(func.count()).select_from(Job)) == 1  # no shard was queued


def test_an_evaluate_job_whose_shard_failed_reads_failed(client: TestClient, settings: Settings) -> None:
    db: Database = client.app.state.db  # type: ignore[attr-defined]
    job = _evaluate(client, settings, db, shards=1)
    assert Worker(settings, db, BUILTIN).run_one(job["id"])
    shard_id = client.get(f"/api/v1/jobs/{job['id']}").json()["result"]["shard_job_ids"][0]
    assert client.post(f"/api/v1/jobs/{shard_id}/cancel").status_code == 200
    shown = client.get(f"/api/v1/jobs/{job['id']}").json()
    assert shown["status"] == "succeeded" and shown["state"] == "failed"  # the summary never runs
    assert shown["work"]["counts"] == {"cancelled": 1, "failed": 1}


def test_a_resumed_evaluate_job_takes_up_its_own_evaluation(client: TestClient, settings: Settings) -> None:
    """A worker that died after the handler queued the shards, before the job was marked done: the job runs again
    and must not start a second evaluation with a second set of shards."""
    from datetime import timedelta

    from sqlalchemy import func, select

    from server.db.base import utcnow
    from server.db.models import Evaluation, Job, JobStatus

    db: Database = client.app.state.db  # type: ignore[attr-defined]
    job = _evaluate(client, settings, db)
    assert Worker(settings, db, BUILTIN).run_one(job["id"])
    first = client.get(f"/api/v1/jobs/{job['id']}").json()["result"]
    with db.write() as s:
        row = s.get(Job, job["id"])
        assert row is not None
        row.status, row.worker_id, row.lease_expires_at = JobStatus.running, "gone", utcnow() - timedelta(seconds=1)
    assert Worker(settings, db, BUILTIN).run_one(
        job["id"]
    )  # the expired lease puts it back in the queue; it runs again
    again = client.get(f"/api/v1/jobs/{job['id']}").json()
    assert again["status"] == "succeeded" and again["attempts"] == 2
    assert again["result"] == first
    with db.read() as s:
        assert s.scalar(select(func.count()).select_from(Evaluation)) == 1
        assert s.scalar(select(func.count()).where(Job.kind == "evaluate_rollouts")) == 2
        assert s.scalar(select(func.count()).where(Job.kind == "summarize_evaluation")) == 1


def test_a_job_that_died_between_evaluation_and_shards_queues_them_once(client: TestClient, settings: Settings) -> None:
    from sqlalchemy import func, select

    from server.db.models import Evaluation, Job
    from server.schemas.job_configs import EvaluateConfig
    from server.services import policy_evaluations

    db: Database = client.app.state.db  # type: ignore[attr-defined]
    job = _evaluate(client, settings, db, shards=2)
    config = EvaluateConfig.model_validate({**job["config"], "task": "reach_tr"})
    artifact_id = int(job["config"]["policy_artifact_id"])
    own = policy_evaluations.create_evaluation(db, job["id"], "reach_tr", "m", artifact_id, config, {})
    assert Worker(settings, db, BUILTIN).run_one(job["id"])
    result = client.get(f"/api/v1/jobs/{job['id']}").json()["result"]
    assert result["evaluation_id"] == own and len(result["shard_job_ids"]) == 2
    with db.read() as s:
        assert s.scalar(select(func.count()).select_from(Evaluation)) == 1
        assert s.scalar(select(func.count()).where(Job.kind == "evaluate_rollouts")) == 2


def test_the_job_shows_its_config_as_it_runs_and_what_differs_from_the_preset(client: TestClient) -> None:
    from ml.policies.config import PRESETS

    job = _submit(client, kind="train_policy", config={"steps": 100, "representation": "gt_2d", "lr": 0.001})
    resolved, preset = job["resolved_config"], job["preset_values"]
    cpu = PRESETS["cpu"]["mlp"]
    # The preset is resolved when the job is submitted: what is stored is what runs.
    assert job["config"] == resolved and job["config"]["batch_size"] == cpu["batch_size"]
    assert resolved["steps"] == 100 and resolved["batch_size"] == cpu["batch_size"] and resolved["lr"] == 0.001
    assert preset["steps"] == cpu["steps"] and preset["batch_size"] == cpu["batch_size"] and preset["lr"] == cpu["lr"]
    assert "representation" not in preset and "seed" not in preset  # fields with a value of their own
    assert resolved["representation"] == {"kind": "gt_2d"}  # gt_2d has none of the descriptor fields
    dd = _submit(client, kind="train_policy", config={"representation": {"kind": "dd_3d", "eta": 0.3}})
    assert dd["config"]["representation"]["reference_erosion"] == PRESETS["cpu"]["representation"]["reference_erosion"]
    assert dd["preset_values"]["representation.eta"] == PRESETS["cpu"]["representation"]["eta"] != 0.3
    assert "representation.eta" in dd["preset_values"] and "representation.kind" not in dd["preset_values"]
    descriptors = _submit(client, kind="train_descriptors", config={"preset": "paper"})
    assert descriptors["resolved_config"]["backbone"] == descriptors["preset_values"]["backbone"] != None  # noqa: E711
    assert _submit(client)["resolved_config"] is None  # a kind without presets


def test_api_answers_hold_no_server_path(client: TestClient, settings: Settings) -> None:
    """Results, errors and logs name files relative to the data folder (as artifact paths do), or by name."""
    from server.db.models import Job, JobStatus

    db: Database = client.app.state.db  # type: ignore[attr-defined]
    job = _submit(client, config={"steps": 1})
    data = settings.data_dir.resolve()
    with db.write() as s:
        row = s.get(Job, job["id"])
        assert row is not None
        row.status = JobStatus.failed
        row.result = {"model_path": str(data / "jobs" / "1" / "policy.pt"), "other": ["/opt/elsewhere/x.pt"]}
        row.error = f'Traceback:\n  File "{Path(__file__).resolve()}", line 3\nOSError: {data}/jobs/1/ckpt.pkl'
    (settings.data_dir / "jobs" / str(job["id"])).mkdir(parents=True, exist_ok=True)
    (settings.data_dir / "jobs" / str(job["id"]) / "log.txt").write_text(f"wrote {data}/jobs/1/policy.pt\n")
    shown = client.get(f"/api/v1/jobs/{job['id']}")
    assert shown.json()["result"] == {"model_path": "jobs/1/policy.pt", "other": ["x.pt"]}
    assert 'File "tests/server/test_api_jobs.py", line 3' in shown.json()["error"]
    assert "OSError: jobs/1/ckpt.pkl" in shown.json()["error"]
    log = client.get(f"/api/v1/jobs/{job['id']}/log").text
    assert log == "wrote jobs/1/policy.pt\n"
    for text in (shown.text, client.get("/api/v1/jobs").text, log):
        assert str(data) not in text and str(Path(__file__).parent) not in text
