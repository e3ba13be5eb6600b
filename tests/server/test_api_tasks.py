"""Tasks through the REST API: the four paper tasks, CRUD, clear 4xx errors."""

from __future__ import annotations

from fastapi.testclient import TestClient


def test_health_and_openapi(client: TestClient) -> None:
    health = client.get("/api/v1/health").json()
    assert health["status"] == "ok"
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert "/api/v1/jobs" in paths and "/api/v1/episodes" in paths


def test_the_four_paper_tasks_exist_after_first_start(client: TestClient) -> None:
    body = client.get("/api/v1/tasks").json()
    assert body["count"] == 4
    assert {t["name"]: t["kind"] for t in body["data"]} == {
        "reach_t": "reach_t",
        "reach_tr": "reach_tr",
        "push_box": "push_box",
        "push_plate": "push_plate",
    }
    reach_tr = next(t for t in body["data"] if t["name"] == "reach_tr")
    assert reach_tr["config"]["success"]["max_translation_m"] == 0.012
    assert reach_tr["config"]["test"]["yaw_range_deg"] == [-30.0, 30.0]


def test_task_crud(client: TestClient) -> None:
    created = client.post("/api/v1/tasks", json={"name": "my reach", "kind": "reach_t", "config": {"object": "plate"}})
    assert created.status_code == 201, created.text
    task = created.json()
    assert client.get(f"/api/v1/tasks/{task['id']}").json()["name"] == "my reach"
    patched = client.patch(f"/api/v1/tasks/{task['id']}", json={"description": "mine"})
    assert patched.json()["description"] == "mine"
    assert client.get("/api/v1/tasks", params={"kind": "reach_t"}).json()["count"] == 2
    assert client.delete(f"/api/v1/tasks/{task['id']}").status_code == 204
    assert client.get(f"/api/v1/tasks/{task['id']}").status_code == 404


def test_duplicate_task_name_is_a_conflict(client: TestClient) -> None:
    response = client.post("/api/v1/tasks", json={"name": "reach_t", "kind": "reach_t"})
    assert response.status_code == 409
    assert "already exists" in response.json()["detail"]
    other = client.post("/api/v1/tasks", json={"name": "other", "kind": "reach_t"}).json()
    assert client.patch(f"/api/v1/tasks/{other['id']}", json={"name": "reach_t"}).status_code == 409


def test_invalid_input_names_the_field(client: TestClient) -> None:
    response = client.post("/api/v1/tasks", json={"name": "x", "kind": "fly_to_moon"})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "kind"]
    response = client.post("/api/v1/tasks", json={"name": "x", "kind": "reach_t", "colour": "red"})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "colour"]
    assert client.get("/api/v1/tasks", params={"limit": 0}).status_code == 422
    assert client.get("/api/v1/tasks/0").status_code == 422
    assert client.get("/api/v1/tasks/99999").status_code == 404
    assert (
        client.post("/api/v1/tasks", content=b"{not json", headers={"content-type": "application/json"}).status_code
        == 422
    )


def test_a_task_with_episodes_cannot_be_deleted(client: TestClient) -> None:
    task = client.get("/api/v1/tasks", params={"kind": "push_box"}).json()["data"][0]
    assert client.post("/api/v1/episodes", json={"task_id": task["id"], "source": "teleop"}).status_code == 201
    response = client.delete(f"/api/v1/tasks/{task['id']}")
    assert response.status_code == 409
    assert client.get(f"/api/v1/tasks/{task['id']}").status_code == 200


def test_pagination(client: TestClient) -> None:
    first = client.get("/api/v1/tasks", params={"limit": 3}).json()
    second = client.get("/api/v1/tasks", params={"limit": 3, "offset": 3}).json()
    assert first["count"] == second["count"] == 4
    assert len(first["data"]) == 3 and len(second["data"]) == 1
    assert {t["id"] for t in first["data"]}.isdisjoint({t["id"] for t in second["data"]})
