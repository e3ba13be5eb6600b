"""The routes the web pages use: the token rules, episode images and replay, success maps, the comparison table
and job lineage."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from server.api.app import create_app
from server.api.auth import COOKIE_NAME
from server.db.engine import Database
from server.jobs.catalogue import BUILTIN
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.settings import Settings
from sim.episode_writer import EpisodeWriter

pytestmark = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)

TOKEN = "s3cret-token"
W, H = 32, 24
K = np.array([[30.0, 0.0, W / 2], [0.0, 30.0, H / 2], [0.0, 0.0, 1.0]])


def _task_id(client: TestClient, name: str = "reach_tr") -> int:
    return int(next(t["id"] for t in client.get("/api/v1/tasks").json()["data"] if t["name"] == name))


def _write_rollout_episode(data_dir: Path, rel: str, frames: int = 3) -> None:
    """A recorded episode with one camera (identity pose: looking down +z) and 3D policy keypoints."""
    with EpisodeWriter.create(data_dir / rel, {"task": "reach_tr", "source": "rollout", "success": False}) as w:
        for t in range(frames):
            rgb = np.zeros((H, W, 3), np.uint8)
            rgb[..., 0] = 40 * t
            w.append(
                {
                    "time": np.float64(0.1 * t),
                    "cameras/left/rgb": rgb,
                    "cameras/left/K": K,
                    "cameras/left/X_WC": np.eye(4),
                    "policy/keypoints": np.array([[0.0, 0.0, 1.0], [0.1 * t, 0.0, 2.0]], np.float32),
                }
            )
        w.finalize()


def _episode(client: TestClient, settings: Settings) -> int:
    """A policy episode row (its store path chosen by the server) and its recording there."""
    body = {"task_id": _task_id(client), "source": "policy", "status": "complete", "frame_count": 3}
    response = client.post("/api/v1/episodes", json=body)
    assert response.status_code == 201, response.text
    _write_rollout_episode(settings.data_dir, response.json()["store_path"])
    return int(response.json()["id"])


def test_every_route_and_page_needs_the_token_when_set(settings: Settings) -> None:
    secured = settings.model_copy(update={"api_token": TOKEN})
    with TestClient(create_app(secured)) as c:
        for path in ("/api/v1/health", "/api/v1/tasks", "/api/v1/jobs", "/api/v1/job-kinds", "/openapi.json"):
            assert c.get(path).status_code == 401, path
        assert c.post("/api/v1/jobs", json={"kind": "count"}).status_code == 401
        assert c.get("/api/v1/tasks", headers={"Authorization": "Bearer nope"}).status_code == 401
        c.cookies.set(COOKIE_NAME, "forged")
        assert c.get("/api/v1/tasks").status_code == 401
        c.cookies.clear()
        page = c.get("/")
        assert page.status_code == 401 and "Token required" in page.text and "text/html" in page.headers["content-type"]
        assert c.get("/app.js").status_code == 401 and c.get("/docs").status_code == 401
        assert c.get("/api/v1/../index.html").status_code in (401, 404)
        assert c.get("/?token=wrong", follow_redirects=False).status_code == 401

        right = {"Authorization": f"Bearer {TOKEN}"}
        assert c.get("/api/v1/tasks", headers=right).status_code == 200
        assert c.get("/app.js", headers=right).status_code == 200
        assert c.post("/api/v1/jobs", json={"kind": "count"}, headers=right).status_code == 201


def test_opening_the_page_with_the_token_sets_a_session_cookie(settings: Settings) -> None:
    secured = settings.model_copy(update={"api_token": TOKEN})
    with TestClient(create_app(secured)) as c:
        response = c.get(f"/?token={TOKEN}&x=1", follow_redirects=False)
        assert response.status_code == 303 and response.headers["location"] == "/?x=1"
        cookie = response.headers["set-cookie"]
        assert cookie.startswith(f"{COOKIE_NAME}=") and "HttpOnly" in cookie and "SameSite=strict" in cookie
        assert TOKEN not in cookie  # a random session key, never the token itself
        # The client keeps the cookie: pages, reads and writes work without a header.
        assert c.get("/").status_code == 200 and "Visuomotor Correspondence" in c.get("/").text
        assert c.get("/api/v1/tasks").status_code == 200
        assert c.post("/api/v1/jobs", json={"kind": "count"}).status_code == 201


def test_without_a_token_everything_is_open_on_loopback(client: TestClient) -> None:
    assert client.get("/").status_code == 200
    assert client.get("/api/v1/health").status_code == 200
    assert client.post("/api/v1/jobs", json={"kind": "count"}).status_code == 201


def test_episode_image_and_thumbnail(client: TestClient, settings: Settings) -> None:
    episode_id = _episode(client, settings)
    full = client.get(f"/api/v1/episodes/{episode_id}/image", params={"camera": "left", "frame": 2})
    assert full.status_code == 200 and full.headers["content-type"] == "image/png"
    image = np.asarray(Image.open(io.BytesIO(full.content)))
    assert image.shape == (H, W, 3) and int(image[0, 0, 0]) == 80  # frame 2's red level
    thumb = client.get(f"/api/v1/episodes/{episode_id}/image", params={"width": 16})
    assert Image.open(io.BytesIO(thumb.content)).size == (16, 12)
    last = client.get(f"/api/v1/episodes/{episode_id}/image", params={"frame": -1})
    assert int(np.asarray(Image.open(io.BytesIO(last.content)))[0, 0, 0]) == 80

    bad_camera = client.get(f"/api/v1/episodes/{episode_id}/image", params={"camera": "right"})
    assert bad_camera.status_code == 422 and "cameras: left" in bad_camera.text
    assert bad_camera.json()["detail"][0]["loc"] == ["query", "camera"]
    bad_frame = client.get(f"/api/v1/episodes/{episode_id}/image", params={"frame": 3})
    assert bad_frame.status_code == 422 and bad_frame.json()["detail"][0]["loc"] == ["query", "frame"]
    assert client.get(f"/api/v1/episodes/{episode_id}/image", params={"width": 2}).status_code == 422
    assert client.get("/api/v1/episodes/999/image").status_code == 404
    no_store = client.post("/api/v1/episodes", json={"task_id": _task_id(client), "source": "teleop"}).json()
    assert client.get(f"/api/v1/episodes/{no_store['id']}/image").status_code == 404


def test_episode_replay_projects_the_policy_keypoints(client: TestClient, settings: Settings) -> None:
    episode_id = _episode(client, settings)
    replay = client.get(f"/api/v1/episodes/{episode_id}/replay").json()
    assert replay["frame_count"] == 3 and replay["time_s"] == [0.0, 0.1, 0.2]
    assert replay["cameras"] == [{"name": "left", "width": W, "height": H}]
    assert replay["has_keypoints"] and replay["attrs"]["source"] == "rollout"
    left = replay["keypoints"]["left"]
    assert left[0] == [[W / 2, H / 2], [W / 2, H / 2]]  # on the optical axis: the principal point
    assert left[2][1] == pytest.approx([W / 2 + 30.0 * 0.2 / 2.0, H / 2])  # u = cx + f x / z
    assert client.get("/api/v1/episodes/424242/replay").status_code == 404


def test_two_cameras_2d_keypoints_are_drawn_each_on_its_own_camera(client: TestClient, settings: Settings) -> None:
    """A two-camera rollout records 2P image keypoints: the first P are the left camera's, the rest the right's."""
    body = {"task_id": _task_id(client), "source": "policy", "status": "complete", "frame_count": 2}
    created = client.post("/api/v1/episodes", json=body).json()
    rel, episode_id = created["store_path"], created["id"]
    attrs = {"task": "reach_tr", "source": "rollout", "keypoint_cameras": ["left", "right"]}
    with EpisodeWriter.create(settings.data_dir / rel, attrs) as w:
        for t in range(2):
            frame: dict[str, Any] = {"time": np.float64(0.1 * t)}
            for cam in ("left", "right"):
                frame[f"cameras/{cam}/rgb"] = np.zeros((H, W, 3), np.uint8)
            # left: the image centre and its top-left corner; right: its bottom-right corner and the centre
            frame["policy/keypoints"] = np.array([[0, 0], [-1, -1], [1, 1], [0, 0]], np.float32)
            w.append(frame)
        w.finalize()
    keypoints = client.get(f"/api/v1/episodes/{episode_id}/replay").json()["keypoints"]
    assert keypoints["left"][1] == [[W / 2 - 0.5, H / 2 - 0.5], [-0.5, -0.5]]
    assert keypoints["right"][1] == [[W - 0.5, H - 0.5], [W / 2 - 0.5, H / 2 - 0.5]]


def _evaluation(client: TestClient, episode_id: int | None) -> dict[str, object]:
    rollouts = [
        {
            "index": i,
            "object_x": 0.01 * i,
            "object_y": 0.02,
            "object_yaw_deg": 10.0 * i,
            "success": i == 0,
            "translation_error_m": 0.002 + 0.01 * i,
            "rotation_error_deg": 0.5 * i,
            "termination": "time_limit",
            "episode_id": episode_id if i == 0 else None,
        }
        for i in range(3)
    ]
    body = {"task_id": _task_id(client), "method": "gt_2d/mlp", "rollouts": rollouts}
    response = client.post("/api/v1/evaluations", json=body)
    assert response.status_code == 201, response.text
    return dict(response.json())


def test_success_map_and_comparison(client: TestClient, settings: Settings) -> None:
    episode_id = _episode(client, settings)
    evaluation = _evaluation(client, episode_id)
    data = client.get(f"/api/v1/evaluations/{evaluation['id']}/success-map").json()
    assert data["task"] == "reach_tr" and data["axes"]["x"]["key"] == "yaw_deg"
    assert [p["index"] for p in data["points"]] == [0, 1, 2]
    first = data["points"][0]
    assert first["episode_id"] == episode_id and first["success"] and first["u"] == 0.0 and first["v"] == 2.0
    assert data["points"][2]["score"] == -2.0 and data["points"][1]["episode_id"] is None
    assert data["success_count"] == 1 and 0 < data["ci95"][0] < 1 / 3 < data["ci95"][1] < 1
    assert client.get("/api/v1/evaluations/999/success-map").status_code == 404

    other = client.post("/api/v1/evaluations", json={"task_id": _task_id(client, "push_box"), "method": "e2e"})
    table = client.get("/api/v1/evaluations/comparison").json()
    assert [r["evaluation_id"] for r in table["rows"]] == [other.json()["id"], evaluation["id"]]
    row = table["rows"][1]
    assert row["method"] == "gt_2d/mlp" and row["success_rate"] == pytest.approx(1 / 3) and row["rollouts"] == 3
    assert table["rows"][0]["ci95"] is None  # no rollouts, no interval
    only = client.get("/api/v1/evaluations/comparison", params={"task_id": _task_id(client)}).json()
    assert only["count"] == 1 and only["rows"][0]["task"] == "reach_tr"
    assert client.get("/api/v1/evaluations/comparison", params={"task_id": 0}).status_code == 422


def test_job_lineage(client: TestClient, app_db: Database) -> None:
    with app_db.write() as s:
        demos = jobs.submit(s, JobCreate(kind="generate_demos", config={"episodes": 1}), BUILTIN).id
        policy = jobs.submit(
            s, JobCreate(kind="train_policy", config={"demos_job_id": demos}, depends_on=[demos]), BUILTIN
        ).id
        evaluate = jobs.submit(
            s, JobCreate(kind="evaluate", config={"policy_job_id": policy}, depends_on=[policy]), BUILTIN
        ).id
        unrelated = jobs.submit(s, JobCreate(kind="count"), BUILTIN).id
        descriptors = jobs.submit(s, JobCreate(kind="train_descriptors", config={"demos_job_id": demos}), BUILTIN).id
        dd = jobs.submit(s, JobCreate(kind="train_policy", config={"descriptor_job_id": descriptors}), BUILTIN).id
    lineage = client.get(f"/api/v1/jobs/{dd}/lineage").json()  # a field of the (nested) representation names a job
    edges = {(e["parent"], e["child"], e["via"]) for e in lineage["edges"]}
    assert (descriptors, dd, "config.representation.descriptor_job_id") in edges
    lineage = client.get(f"/api/v1/jobs/{policy}/lineage").json()
    assert [n["id"] for n in lineage["nodes"]] == [demos, policy, evaluate]
    assert unrelated not in [n["id"] for n in lineage["nodes"]]
    edges = {(e["parent"], e["child"], e["via"]) for e in lineage["edges"]}
    assert (demos, policy, "depends_on") in edges and (demos, policy, "config.demos_job_id") in edges
    assert (policy, evaluate, "config.policy_job_id") in edges
    assert [n["id"] for n in client.get(f"/api/v1/jobs/{unrelated}/lineage").json()["nodes"]] == [unrelated]
    assert client.get("/api/v1/jobs/999/lineage").status_code == 404


def test_the_replay_names_the_policy_by_artifact_never_by_server_path(
    client: TestClient, settings: Settings, app_db: Database
) -> None:
    """Rollouts recorded the policy file's absolute path in their attrs; viewers get its artifact and evaluation."""
    from server.db.models import Artifact

    body = {"task_id": _task_id(client), "source": "policy", "status": "complete", "frame_count": 1}
    created = client.post("/api/v1/episodes", json=body).json()
    policy_file = settings.data_dir.resolve() / "jobs" / "3" / "policy.pt"
    attrs = {"task": "reach_tr", "source": "rollout", "policy": str(policy_file), "seed": 4}
    with EpisodeWriter.create(settings.data_dir / created["store_path"], attrs) as w:
        w.append({"time": np.float64(0.0), "cameras/left/rgb": np.zeros((H, W, 3), np.uint8)})
        w.finalize()
    with app_db.write() as s:
        artifact = Artifact(kind="policy", path="jobs/3/policy.pt")
        s.add(artifact)
        s.flush()
        artifact_id = artifact.id
    rollout = {"index": 0, "object_x": 0.0, "object_y": 0.0, "object_yaw_deg": 0.0, "success": True,
               "episode_id": created["id"]}  # fmt: skip
    evaluation = client.post(
        "/api/v1/evaluations",
        json={"task_id": _task_id(client), "method": "m", "policy_artifact_id": artifact_id, "rollouts": [rollout]},
    ).json()
    response = client.get(f"/api/v1/episodes/{created['id']}/replay")
    replay = response.json()
    assert replay["policy_artifact_id"] == artifact_id and replay["evaluation_id"] == evaluation["id"]
    assert replay["attrs"]["seed"] == 4 and "policy" not in replay["attrs"]
    assert str(settings.data_dir.resolve()) not in response.text
    demo = _episode(client, settings)  # not a rollout of any evaluation
    assert client.get(f"/api/v1/episodes/{demo}/replay").json()["policy_artifact_id"] is None


def test_an_invalid_query_parameter_is_located_in_the_query(client: TestClient, settings: Settings) -> None:
    """`GET /descriptor-images` checks its parameters as one image reference; the error names the parameter."""
    params = {"model_artifact_id": 5, "episode_id": 424242, "frame": 0, "camera": "left"}
    missing = client.get("/api/v1/descriptor-images", params=params)
    assert missing.status_code == 422, missing.text
    assert missing.json()["detail"][0]["loc"] == ["query", "episode_id"]
    episode_id = _episode(client, settings)
    frame = client.get("/api/v1/descriptor-images", params={**params, "episode_id": episode_id, "frame": 9})
    assert frame.status_code == 422 and frame.json()["detail"][0]["loc"] == ["query", "frame"]
    camera = client.get("/api/v1/descriptor-images", params={**params, "episode_id": episode_id, "camera": "top"})
    assert camera.json()["detail"][0]["loc"] == ["query", "camera"]
    # A body's field keeps its location.
    body = client.post("/api/v1/jobs", json={"kind": "count", "depends_on": [424242]})
    assert body.json()["detail"][0]["loc"] == ["body", "depends_on", "0"]
