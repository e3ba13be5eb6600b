"""The server owns every path it deletes: random store paths and ids thrown at create and delete never touch
another episode's data (property tests over a real app, a real SQLite file and real folders)."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server.db.engine import Database
from server.db.models import Episode, EpisodeSource, EpisodeStatus, Rollout, Task
from server.services import store_paths
from server.settings import Settings

SEGMENTS = st.sampled_from(
    [
        *("episodes", "reach_tr", "reach_t", "job1", "teleop", "api", "rollouts", "evaluation_1", "jobs", "artifacts"),
        *("ep_00000.zarr", "ep_00001.zarr", "x.zarr", "..", ".", "", "~", " ", "a\\b", "%", "_"),
    ]
)
KEPT_EVALUATION = 1
ORIGIN = {"object_x": 0.0, "object_y": 0.0, "object_yaw_deg": 0.0}
SETTINGS = settings(max_examples=50, deadline=None, suppress_health_check=list(HealthCheck))
PATHS = st.one_of(
    st.lists(SEGMENTS, min_size=0, max_size=6).map("/".join),
    # what a database can hold as a legacy row's path (PostgreSQL text holds no NUL, UTF-8 no lone surrogate)
    st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=40),
    st.sampled_from(["/", "/etc", "episodes/", "episodes//reach_tr", "./episodes", "episodes/reach_tr/job1"]),
)


def _demos(client: TestClient, db: Database, data_dir: Path) -> dict[int, Path]:
    """Two expert demonstrations and a rollout recording of evaluation 1, stored where the server's recorders put
    them."""
    with db.read() as s:
        task_id = s.query(Task).filter_by(name="reach_tr").one().id
    evaluation = client.post("/api/v1/evaluations", json={"task_id": task_id, "rollouts": []}).json()
    assert evaluation["id"] == KEPT_EVALUATION
    with db.write() as s:
        rels = [
            store_paths.expert_episode("reach_tr", "job1", 0),
            store_paths.expert_episode("reach_tr", "job1", 1),
            store_paths.rollout_episode("reach_tr", KEPT_EVALUATION, 0),
        ]
        rows = [
            Episode(task_id=task_id, source=src, status=EpisodeStatus.complete, store_path=rel)
            for rel, src in zip(rels, (EpisodeSource.expert, EpisodeSource.expert, EpisodeSource.policy), strict=True)
        ]
        s.add_all(rows)
        s.flush()
        ids = [r.id for r in rows]
        recorded = Rollout(evaluation_id=KEPT_EVALUATION, index=0, success=True, episode_id=ids[2], **ORIGIN)
        s.add(recorded)
    for rel in rels:
        (data_dir / rel).mkdir(parents=True)
        (data_dir / rel / "zarr.json").write_text("{}")
    (data_dir / "jobs" / "1").mkdir(parents=True)
    (data_dir / "jobs" / "1" / "policy.pt").write_bytes(b"weights")
    return {i: data_dir / rel for i, rel in zip(ids, rels, strict=True)}


def _untouched(client: TestClient, kept: dict[int, Path], data_dir: Path) -> None:
    for episode_id, folder in kept.items():
        assert (folder / "zarr.json").is_file(), folder
        assert client.get(f"/api/v1/episodes/{episode_id}").json()["status"] == "complete"
    assert (data_dir / "jobs" / "1" / "policy.pt").is_file()


def test_random_store_paths_and_ids_never_touch_another_episode(
    client: TestClient, app_db: Database, settings: Settings
) -> None:
    data_dir = settings.data_dir
    kept = _demos(client, app_db, data_dir)
    task_id = client.get("/api/v1/tasks", params={"kind": "reach_tr"}).json()["data"][0]["id"]

    @SETTINGS
    @given(path=PATHS, legacy=st.booleans(), extra_id=st.integers(min_value=-5, max_value=2**63 + 5))
    def attack(path: str, legacy: bool, extra_id: int) -> None:
        # A client may never name a store path.
        body = {"task_id": task_id, "source": "teleop", "store_path": path}
        assert client.post("/api/v1/episodes", json=body).status_code == 422
        if legacy:  # a row from before paths were derived may hold any path: deleting it still touches no one
            with app_db.write() as s:
                if s.query(Episode).filter_by(store_path=path).first() is None:
                    row = Episode(task_id=task_id, source=EpisodeSource.teleop, store_path=path)
                    s.add(row)
                    s.flush()
                    victim = row.id
                else:
                    victim = None
            if victim is not None:
                assert client.delete(f"/api/v1/episodes/{victim}").status_code == 204
        else:
            created = client.post("/api/v1/episodes", json={"task_id": task_id, "source": "policy"}).json()
            assert store_paths.owned_store(data_dir, created["store_path"]) is not None
            rollout = {"index": 0, "object_x": 0, "object_y": 0, "object_yaw_deg": 0, "success": True}
            for episode_id in (created["id"], *kept):
                evaluation = client.post(
                    "/api/v1/evaluations",
                    json={"task_id": task_id, "rollouts": [{**rollout, "episode_id": episode_id}]},
                )
                if evaluation.status_code == 201:
                    assert client.delete(f"/api/v1/evaluations/{evaluation.json()['id']}").status_code == 204
            assert client.delete(f"/api/v1/episodes/{created['id']}").status_code == 204
        if extra_id not in kept:
            assert client.delete(f"/api/v1/episodes/{extra_id}").status_code in (404, 422)
        if extra_id != KEPT_EVALUATION:
            assert client.delete(f"/api/v1/evaluations/{extra_id}").status_code in (404, 422)
        _untouched(client, kept, data_dir)

    attack()


def test_owned_store_is_one_group_inside_the_episodes_folder(tmp_path: Path) -> None:
    """Only the paths the server's recorders make are owned; nothing above an episode's group ever is."""
    for rel in (
        store_paths.expert_episode("reach_tr", "job7", 3),
        store_paths.teleop_episode("push box"),
        store_paths.api_episode("reach_t"),
        store_paths.rollout_episode("push_plate", 12, 40),
    ):
        owned = store_paths.owned_store(tmp_path, rel)
        assert owned == (tmp_path / rel).resolve() and owned.name.endswith(".zarr")
    not_owned = ["episodes", "episodes/reach_t", "episodes/reach_t/job1", "jobs/1", "artifacts", ".", "", "/etc"]
    not_owned += ["episodes/x.zarr", "episodes/reach_t/a.zarr/b.zarr", "episodes/reach_t/../../jobs/x.zarr"]
    not_owned += ["episodes/reach_t/.hidden/x.zarr", "episodes/reach_t/job1/"]
    for rel in not_owned:
        assert store_paths.owned_store(tmp_path, rel) is None, rel
    # A symbolic link that leads out of the episodes folder is not followed.
    (tmp_path / "episodes" / "reach_t").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    (tmp_path / "episodes" / "reach_t" / "link").symlink_to(tmp_path / "outside")
    assert store_paths.owned_store(tmp_path, "episodes/reach_t/link/ep.zarr") is None
