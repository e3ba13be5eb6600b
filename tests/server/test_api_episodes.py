"""Episodes through the REST API: create, filter, label, discard, delete."""

from __future__ import annotations

from fastapi.testclient import TestClient


def _task_id(client: TestClient, name: str) -> int:
    tasks = client.get("/api/v1/tasks").json()["data"]
    return next(t["id"] for t in tasks if t["name"] == name)


def test_episode_lifecycle_and_filters(client: TestClient) -> None:
    reach = _task_id(client, "reach_t")
    plate = _task_id(client, "push_plate")
    made = [
        client.post(
            "/api/v1/episodes",
            json={
                "task_id": task,
                "source": source,
                "split": split,
                "object_x": 0.01,
                "object_yaw_deg": 5.0,
                "seed": 7,
            },
        )
        for task, source, split in [
            (reach, "expert", "train"),
            (reach, "teleop", "test"),
            (plate, "expert", "train"),
        ]
    ]
    assert all(r.status_code == 201 for r in made), [r.text for r in made]
    first = made[0].json()
    assert first["status"] == "recording" and first["store_path"].startswith("episodes/reach_t/")
    assert client.get("/api/v1/episodes", params={"task_id": reach}).json()["count"] == 2
    assert client.get("/api/v1/episodes", params={"source": "expert"}).json()["count"] == 2
    assert client.get("/api/v1/episodes", params={"split": "test", "task_id": reach}).json()["count"] == 1

    labelled = client.patch(
        f"/api/v1/episodes/{first['id']}", json={"status": "complete", "success": True, "frame_count": 40}
    ).json()
    assert labelled["success"] is True and labelled["frame_count"] == 40
    assert client.get("/api/v1/episodes", params={"success": True}).json()["count"] == 1
    discarded = client.patch(f"/api/v1/episodes/{first['id']}", json={"status": "discarded"}).json()
    assert discarded["status"] == "discarded"
    assert client.delete(f"/api/v1/episodes/{first['id']}").status_code == 204
    assert client.get(f"/api/v1/episodes/{first['id']}").status_code == 404


def test_episode_errors(client: TestClient) -> None:
    response = client.post("/api/v1/episodes", json={"task_id": 9999, "source": "teleop"})
    assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["body", "task_id"]
    reach = _task_id(client, "reach_t")
    # The server derives every store path: a client may not name one, not even a harmless one.
    for chosen in ("episodes/a.zarr", "episodes", "/etc/passwd"):
        response = client.post("/api/v1/episodes", json={"task_id": reach, "source": "teleop", "store_path": chosen})
        assert response.status_code == 422, chosen
        assert response.json()["detail"][0]["loc"] == ["body", "store_path"]
    ok = client.post("/api/v1/episodes", json={"task_id": reach, "source": "teleop"})
    assert ok.status_code == 201
    assert client.patch(f"/api/v1/episodes/{ok.json()['id']}", json={"status": None}).status_code == 422
    assert client.patch("/api/v1/episodes/424242", json={"success": False}).status_code == 404
