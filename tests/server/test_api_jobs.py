"""Jobs through the REST API: submit with validated configs, lineage, cancel, metrics, artifacts, download."""

from __future__ import annotations

from fastapi.testclient import TestClient

from server.db.engine import Database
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
    assert Worker(settings, db).run_one()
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
