"""Evaluations and their rollouts through the REST API."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from ml.evaluation.rollouts import RolloutRecord
from server.db.engine import Database
from server.db.models import Rollout
from server.services.policy_evaluations import ShardPlan, store_rollout
from server.settings import Settings
from sim.task_runtime import ObjectConfig


def test_evaluation_with_rollouts(client: TestClient) -> None:
    task = client.get("/api/v1/tasks", params={"kind": "reach_tr"}).json()["data"][0]
    rollouts = [
        {
            "index": i,
            "object_x": 0.0,
            "object_y": 0.01 * i,
            "object_yaw_deg": float(i),
            "success": i % 4 != 0,
            "translation_error_m": 0.001 * i,
            "rotation_error_deg": 0.1 * i,
            "termination": "time_limit",
        }
        for i in range(8)
    ]
    response = client.post("/api/v1/evaluations", json={"task_id": task["id"], "method": "dd_2d", "rollouts": rollouts})
    assert response.status_code == 201, response.text
    evaluation = response.json()
    assert evaluation["rollout_count"] == 8 and evaluation["success_count"] == 6
    assert evaluation["success_rate"] == 0.75
    page = client.get(f"/api/v1/evaluations/{evaluation['id']}/rollouts", params={"limit": 5}).json()
    assert page["count"] == 8 and [r["index"] for r in page["data"]] == [0, 1, 2, 3, 4]
    assert client.get("/api/v1/evaluations", params={"method": "dd_2d"}).json()["count"] == 1
    assert client.get("/api/v1/evaluations", params={"method": "e2e"}).json()["count"] == 0
    assert client.delete(f"/api/v1/evaluations/{evaluation['id']}").status_code == 204
    assert client.get(f"/api/v1/evaluations/{evaluation['id']}/rollouts").status_code == 404


def test_evaluation_errors_name_the_field(client: TestClient) -> None:
    response = client.post("/api/v1/evaluations", json={"task_id": 777})
    assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["body", "task_id"]
    task = client.get("/api/v1/tasks").json()["data"][0]
    bad = {"index": 0, "object_x": 0, "object_y": 0, "object_yaw_deg": 0, "success": True, "episode_id": 55}
    response = client.post("/api/v1/evaluations", json={"task_id": task["id"], "rollouts": [bad]})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "rollouts", "0", "episode_id"]


def _record_rollout(app_db: Database, data_dir: Path, evaluation_id: int, task: str, task_id: int, index: int) -> int:
    """What a rollout shard stores for one recorded rollout (the recording, its episode row, the rollout row)."""
    record = RolloutRecord(index, ObjectConfig(0.0, 0.0, 0.0), index, True, 1.0, 0.0, 0.0, "time_limit", 1, 0.1, 0.1)
    plan = ShardPlan(evaluation_id, task, task_id, data_dir / "policy.pt", [], 0, data_dir, None)
    record.path = plan.record_path(index)
    record.path.mkdir(parents=True)
    rollout_id = store_rollout(app_db, data_dir, plan, record)
    with app_db.read() as s:
        rollout = s.get(Rollout, rollout_id)
        assert rollout is not None and rollout.episode_id is not None
        return rollout.episode_id


def test_deleting_an_evaluation_deletes_the_episodes_its_shards_recorded(
    client: TestClient, app_db: Database, settings: Settings
) -> None:
    task = client.get("/api/v1/tasks", params={"kind": "reach_tr"}).json()["data"][0]
    evaluation = client.post("/api/v1/evaluations", json={"task_id": task["id"], "rollouts": []}).json()
    assert evaluation["id"] == 1
    folder = settings.data_dir / "episodes" / "reach_tr" / "rollouts" / "evaluation_1"
    recorded = _record_rollout(app_db, settings.data_dir, 1, task["name"], task["id"], 0)
    (folder / "rollout_00001.zarr.partial").mkdir(parents=True)  # a shard killed mid-rollout
    kept = client.post("/api/v1/episodes", json={"task_id": task["id"], "source": "expert"}).json()
    assert client.delete(f"/api/v1/evaluations/{evaluation['id']}").status_code == 204
    assert client.get(f"/api/v1/episodes/{recorded}").status_code == 404
    assert not folder.exists()
    assert client.get(f"/api/v1/episodes/{kept['id']}").status_code == 200  # other episodes stay
    # An evaluation whose only recording was cut off: its folder goes too.
    evaluation = client.post("/api/v1/evaluations", json={"task_id": task["id"], "rollouts": []}).json()
    partial = settings.data_dir / "episodes" / "reach_tr" / "rollouts" / f"evaluation_{evaluation['id']}"
    (partial / "rollout_00000.zarr.partial").mkdir(parents=True)
    assert client.delete(f"/api/v1/evaluations/{evaluation['id']}").status_code == 204
    assert not partial.exists()


def test_an_evaluation_cannot_claim_a_demonstration(client: TestClient, settings: Settings) -> None:
    """A rollout may not name a demonstration; a policy episode it names but did not record survives its delete."""
    task = client.get("/api/v1/tasks", params={"kind": "reach_tr"}).json()["data"][0]
    demo = client.post("/api/v1/episodes", json={"task_id": task["id"], "source": "expert"}).json()
    (settings.data_dir / demo["store_path"]).mkdir(parents=True)
    row = {"index": 0, "object_x": 0, "object_y": 0, "object_yaw_deg": 0, "success": True, "episode_id": demo["id"]}
    response = client.post("/api/v1/evaluations", json={"task_id": task["id"], "rollouts": [row]})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "rollouts", "0", "episode_id"]
    other = client.post("/api/v1/episodes", json={"task_id": task["id"], "source": "policy"}).json()
    (settings.data_dir / other["store_path"]).mkdir(parents=True)
    row["episode_id"] = other["id"]
    evaluation = client.post("/api/v1/evaluations", json={"task_id": task["id"], "rollouts": [row]}).json()
    assert client.delete(f"/api/v1/evaluations/{evaluation['id']}").status_code == 204
    for episode in (demo, other):
        assert client.get(f"/api/v1/episodes/{episode['id']}").status_code == 200
        assert (settings.data_dir / episode["store_path"]).is_dir()
