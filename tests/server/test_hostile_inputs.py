"""Hostile inputs: paths, numbers, nesting, text and headers a prober sends get a 4xx naming the field, never a
5xx, and never leave a row that breaks a list for everyone.

Against the real app (TestClient over create_app on a SQLite file). Extend `CASES` with every new input: one line
each, the request and the answer it must get. Bodies are raw JSON text, because NaN, Infinity, 1e400 and lone
surrogates (`\\ud800`) are what a hostile client sends and what `json=` cannot.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from server.api.app import create_app
from server.db.engine import Database
from server.db.models import Episode, Job, JobStatus
from server.errors import InvalidInputError
from server.jobs import preflight
from server.jobs.catalogue import BUILTIN
from server.queue.context import checkpoint_folder
from server.queue.worker import Worker
from server.schemas.common import MAX_JSON_BYTES, MAX_JSON_DEPTH
from server.schemas.job_configs import GenerateDemosConfig
from server.settings import Settings
from sim.tasks import TaskConfig, paper_tasks

BIG_INT = str(2**70)
INT64_OVER = str(2**63)
LISTS = ("/tasks", "/episodes", "/jobs", "/evaluations", "/evaluations/comparison")


def nested(levels: int, leaf: str = "1") -> str:
    """A JSON object `levels` objects deep, itself included: nested(2) == '{"a":{"a":1}}'."""
    return '{"a":' * levels + leaf + "}" * levels


def task(fields: str = "", name: str = "t") -> str:
    """A reach_t task body with more raw JSON fields."""
    return f'{{"name": "{name}", "kind": "reach_t"' + (f", {fields}" if fields else "") + "}"


def episode(fields: str) -> str:
    return f'{{"task_id": 1, "source": "expert", {fields}}}'


def evaluation(fields: str) -> str:
    return f'{{"task_id": 1, {fields}}}'


def job(kind: str, config: str) -> str:
    return f'{{"kind": "{kind}", "config": {config}}}'


def config(*names: str) -> tuple[str, ...]:
    """The location of a field of a body's `config`."""
    return ("body", "config", *names)


@dataclass(frozen=True)
class Case:
    """One hostile request (under /api/v1) and the answer it must get; `loc` is the field a 422 names."""

    name: str
    method: str
    path: str
    body: str | None = None
    status: int = 422
    loc: tuple[str, ...] | None = None
    headers: tuple[tuple[str, str], ...] = (("content-type", "application/json"),)


JSON = {"content-type": "application/json"}
HEATMAP = (
    '{"model_artifact_id": 1, "source": {"episode_id": 1, "frame": 0, "camera": "left", "u": 0, "v": 0}, '
    '"targets": [{"episode_id": 1, "frame": 0, "camera": "left"}]'
)
ROLLOUT = '{"index": 0, "object_x": 0, "object_y": 0, "object_yaw_deg": 0, "success": true'
PLATE = '"object": "plate"'

CASES = [
    # --- paths and query strings
    Case("id zero", "GET", "/tasks/0", loc=("path", "task_id")),
    Case("negative id", "GET", "/tasks/-1", loc=("path", "task_id")),
    Case("id past int64", "GET", f"/tasks/{INT64_OVER}", loc=("path", "task_id")),
    Case("id 2**70", "DELETE", f"/episodes/{BIG_INT}", loc=("path", "episode_id")),
    Case("id not a number", "GET", "/jobs/abc", loc=("path", "job_id")),
    Case("id as a float", "GET", "/jobs/1e3", loc=("path", "job_id")),
    Case("id not a number, int route", "DELETE", "/evaluations/null,null", status=404),
    Case("traversal in the path", "GET", "/artifacts/..%2F..%2Fetc%2Fpasswd", status=404),
    Case("unknown path", "GET", "/nothing/here", status=404),
    Case("method the path lacks", "DELETE", "/evaluations/comparison", status=405),
    Case("GET of a POST route", "GET", "/heatmaps", status=405),
    Case("limit past int64", "GET", f"/episodes?limit={BIG_INT}", loc=("query", "limit")),
    Case("negative offset", "GET", "/tasks?offset=-1", loc=("query", "offset")),
    Case("frame past the bound", "GET", "/episodes/1/image?frame=99999999999", loc=("query", "frame")),
    Case("unknown query parameter", "GET", "/jobs?staus=queued", loc=("query", "staus")),
    Case("nameless query parameter", "GET", "/tasks?=false", loc=("query", "")),
    Case("one-valued query parameter given twice", "GET", "/bench-runs?name=a&name=b", loc=("query", "name")),
    Case("paging given twice", "GET", "/jobs?limit=5&limit=500", loc=("query", "limit")),
    Case("NUL in a query filter", "GET", "/jobs?kind=a%00b", loc=("query", "kind")),
    Case("NUL in a metric name", "GET", "/jobs/1/metrics?name=%00", loc=("query", "name")),
    Case(
        "NUL as a descriptor image's camera",
        "GET",
        "/descriptor-images?camera=%00&episode_id=1&frame=0&model_artifact_id=1",
        loc=("query", "camera"),
    ),
    # --- numbers
    Case("NaN duration", "POST", "/episodes", episode('"duration_s": NaN'), loc=("body", "duration_s")),
    Case("Infinity coordinate", "POST", "/episodes", episode('"object_x": Infinity'), loc=("body", "object_x")),
    Case("-Infinity yaw", "POST", "/episodes", episode('"object_yaw_deg": -Infinity'), loc=("body", "object_yaw_deg")),
    Case("1e400 duration", "POST", "/episodes", episode('"duration_s": 1e400'), loc=("body", "duration_s")),
    Case("NaN in an update", "PATCH", "/episodes/1", '{"duration_s": NaN}', loc=("body", "duration_s")),
    Case("seed past int64", "POST", "/episodes", episode(f'"seed": {BIG_INT}'), loc=("body", "seed")),
    Case("a boolean for a number", "POST", "/episodes", episode('"seed": false'), loc=("body", "seed")),
    Case(
        "an id past PostgreSQL's INTEGER",
        "POST",
        "/episodes",
        '{"task_id": 2147483648, "source": "expert"}',
        loc=("body", "task_id"),
    ),
    Case(
        "task id 2**70", "POST", "/episodes", f'{{"task_id": {BIG_INT}, "source": "expert"}}', loc=("body", "task_id")
    ),
    Case("NaN sigma", "POST", "/heatmaps", HEATMAP + ', "sigma": NaN}', loc=("body", "sigma")),
    Case("Infinity sigma", "POST", "/heatmaps", HEATMAP + ', "sigma": Infinity}', loc=("body", "sigma")),
    Case(
        "NaN in a rollout",
        "POST",
        "/evaluations",
        evaluation(f'"rollouts": [{ROLLOUT}, "translation_error_m": NaN}}]'),
        loc=("body", "rollouts", "0", "translation_error_m"),
    ),
    Case("NaN in an evaluation config", "POST", "/evaluations", evaluation('"config": {"a": NaN}'), loc=config()),
    Case("1e400 in an evaluation config", "POST", "/evaluations", evaluation('"config": {"a": [1e400]}'), loc=config()),
    Case(
        "int past int64 in a config", "POST", "/evaluations", evaluation(f'"config": {{"n": {BIG_INT}}}'), loc=config()
    ),
    Case("Infinity in a task config", "POST", "/tasks", task('"config": {"time_limit_s": Infinity}'), loc=config()),
    Case("1e400 lr", "POST", "/jobs", job("train_descriptors", '{"lr": 1e400}'), loc=config()),
    Case("NaN lr", "POST", "/jobs", job("train_policy", '{"lr": NaN}'), loc=config()),
    Case(
        "parent id 2**70",
        "POST",
        "/jobs",
        f'{{"kind": "count", "depends_on": [{BIG_INT}]}}',
        loc=("body", "depends_on", "0"),
    ),
    Case(
        "parent id 2**63",
        "POST",
        "/jobs",
        f'{{"kind": "count", "depends_on": [{INT64_OVER}]}}',
        loc=("body", "depends_on", "0"),
    ),
    Case("priority 1e400", "POST", "/jobs", '{"kind": "count", "priority": 1e400}', loc=("body", "priority")),
    # --- nesting and size of free-form JSON
    Case("task config 400 deep", "POST", "/tasks", task(f'"config": {nested(400)}'), loc=config()),
    Case("evaluation config 400 deep", "POST", "/evaluations", evaluation(f'"config": {nested(400)}'), loc=config()),
    Case("job config a level too deep", "POST", "/jobs", job("count", nested(MAX_JSON_DEPTH + 1)), loc=config()),
    Case(
        "config at the depth limit",
        "POST",
        "/evaluations",
        evaluation(f'"config": {nested(MAX_JSON_DEPTH)}'),
        status=201,
    ),
    Case(
        "lists nested too deep",
        "POST",
        "/evaluations",
        evaluation('"config": {"a": ' + "[" * 40 + "]" * 40 + "}"),
        loc=config(),
    ),
    Case("nested too deep to parse", "POST", "/tasks", task(f'"config": {nested(20_000)}'), status=400),
    Case(
        "config over the size limit",
        "POST",
        "/evaluations",
        evaluation(f'"config": {{"a": "{"x" * MAX_JSON_BYTES}"}}'),
        loc=config(),
    ),
    # --- text
    Case(
        "lone surrogate in a description",
        "POST",
        "/tasks",
        task('"description": "\\ud800"'),
        loc=("body", "description"),
    ),
    Case("NUL in a description", "POST", "/tasks", task('"description": "a\\u0000b"'), loc=("body", "description")),
    Case("lone surrogate in a name", "POST", "/tasks", task(name="\\udfff"), loc=("body", "name")),
    Case("NUL in a config key", "POST", "/evaluations", evaluation('"config": {"\\u0000": 1}'), loc=config()),
    Case("lone surrogate in a config value", "POST", "/jobs", job("count", '{"note": "\\udc80"}'), loc=config()),
    Case("NUL in a method", "POST", "/evaluations", evaluation('"method": "\\u0000"'), loc=("body", "method")),
    Case(
        "NUL in a camera",
        "POST",
        "/heatmaps",
        HEATMAP.replace('"left", "u"', '"\\u0000", "u"') + "}",
        loc=("body", "source", "camera"),
    ),
    # --- headers and bodies
    Case("body over the limit", "POST", "/tasks", task(f'"description": "{"x" * 1_100_000}"'), status=413),
    Case("not JSON", "POST", "/tasks", "{not json", loc=("body", "1")),
    Case("empty body", "POST", "/tasks", "", loc=("body",)),
    Case(
        "JSON sent as text/plain",
        "POST",
        "/jobs",
        '{"kind": "count"}',
        loc=("body",),
        headers=(("content-type", "text/plain"),),
    ),
    Case("JSON without a content type", "POST", "/jobs", '{"kind": "count"}', loc=("body",), headers=()),
    # --- task configs: validated against the task kind's model on create and update
    Case("task without a config", "POST", "/tasks", task(name="mytask"), status=201),
    Case(
        "unknown task config field",
        "POST",
        "/tasks",
        task(f'"config": {{{PLATE}, "nonsense": true}}'),
        loc=config("nonsense"),
    ),
    Case(
        "task config of another kind",
        "POST",
        "/tasks",
        task(f'"config": {{"kind": "push_box", {PLATE}}}'),
        loc=config("kind"),
    ),
    Case(
        "task config without its object", "POST", "/tasks", task('"config": {"time_limit_s": 5}'), loc=config("object")
    ),
    Case(
        "endless task",
        "POST",
        "/tasks",
        task(f'"config": {{{PLATE}, "time_limit_s": 1e9}}'),
        loc=config("time_limit_s"),
    ),
    Case(
        "nonsense task update",
        "PATCH",
        "/tasks/1",
        f'{{"config": {{{PLATE}, "nonsense": true}}}}',
        loc=config("nonsense"),
    ),
    # --- resource bombs: bounds on every config field that sizes work
    Case(
        "demos at 100000 px",
        "POST",
        "/jobs",
        job("generate_demos", '{"resolution": [100000, 100000]}'),
        loc=config("resolution", "0"),
    ),
    Case(
        "demos at 4100 x 16",
        "POST",
        "/jobs",
        job("generate_demos", '{"resolution": [4100, 16]}'),
        loc=config("resolution", "0"),
    ),
    Case(
        "demos at 16 x 15",
        "POST",
        "/jobs",
        job("generate_demos", '{"resolution": [16, 15]}'),
        loc=config("resolution", "1"),
    ),
    Case("100000 demos", "POST", "/jobs", job("generate_demos", '{"episodes": 100000}'), loc=config("episodes")),
    Case(
        "descriptors at 100000 px",
        "POST",
        "/jobs",
        job("train_descriptors", '{"image_size": [100000, 100000]}'),
        loc=config("image_size", "0"),
    ),
    Case(
        "crop at 100000 px",
        "POST",
        "/jobs",
        job("train_descriptors", '{"crop_size": [100000, 100000]}'),
        loc=config("crop_size", "0"),
    ),
    Case(
        "1e9 non-matches",
        "POST",
        "/jobs",
        job("train_descriptors", '{"non_matches_per_match": 1e9}'),
        loc=config("non_matches_per_match"),
    ),
    Case(
        "1e12 eval pairs", "POST", "/jobs", job("train_descriptors", '{"eval_pairs": 1e12}'), loc=config("eval_pairs")
    ),
    Case(
        "1e9 matches",
        "POST",
        "/jobs",
        job("train_descriptors", '{"matches_per_pair": 1e9}'),
        loc=config("matches_per_pair"),
    ),
    Case(
        "episode id 2**70",
        "POST",
        "/jobs",
        job("train_descriptors", f'{{"episode_ids": [1, {BIG_INT}]}}'),
        loc=config(),
    ),
    Case(
        "sequence length 1e9",
        "POST",
        "/jobs",
        job("train_policy", '{"sequence_length": 1e9}'),
        loc=config("sequence_length"),
    ),
    Case(
        "policy images at 0 px",
        "POST",
        "/jobs",
        job("train_policy", '{"representation": "e2e", "image_size": [0, 0]}'),
        loc=config("representation", "e2e", "image_size", "0"),
    ),
    Case(
        "demos job id 2**70",
        "POST",
        "/jobs",
        job("train_policy", f'{{"demos_job_id": {BIG_INT}}}'),
        loc=config(),
    ),
    Case("demos job id 0", "POST", "/jobs", job("train_policy", '{"demos_job_id": 0}'), loc=config("demos_job_id")),
    Case(
        "episode id 0",
        "POST",
        "/jobs",
        job("train_descriptors", '{"episode_ids": [1, 0]}'),
        loc=config("episode_ids", "1"),
    ),
    Case("1e9 evaluation shards", "POST", "/jobs", job("evaluate", '{"shards": 1e9}'), loc=config("shards")),
    Case(
        "1e9 rollout shards",
        "POST",
        "/jobs",
        job("evaluate_rollouts", '{"evaluation_id": 1, "shards": 1e9}'),
        loc=config("shards"),
    ),
    Case(
        "shard beyond the shards",
        "POST",
        "/jobs",
        job("evaluate_rollouts", '{"evaluation_id": 1, "shard": 5, "shards": 2}'),
        loc=config(),
    ),
    Case(
        "ensemble member 2**70",
        "POST",
        "/jobs",
        job("ensemble_policy", f'{{"policy_job_ids": [1, {BIG_INT}]}}'),
        loc=config(),
    ),
]


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """One app for the whole table (every case is refused, or adds a row no other case looks at)."""
    tmp = tmp_path_factory.mktemp("hostile")
    settings = Settings(data_dir=tmp / "data", database_url=f"sqlite:///{tmp / 'vmc.db'}", allowed_hosts=["testserver"])
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


def strict_json(text: str) -> object:
    """Parse as strict JSON: NaN / Infinity are not JSON, and a lone surrogate cannot be encoded as UTF-8."""

    def refuse(constant: str) -> object:
        raise AssertionError(f"{constant} in an answer")

    return json.loads(text.encode("utf-8").decode("utf-8"), parse_constant=refuse)


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_a_hostile_input_gets_its_answer(api: TestClient, case: Case) -> None:
    content = None if case.body is None else case.body.encode("utf-8", "surrogatepass")
    response = api.request(case.method, f"/api/v1{case.path}", content=content, headers=dict(case.headers))
    assert response.status_code == case.status, response.text[:500]
    body = strict_json(response.text)  # the error handler answers plain JSON whatever the input held
    if case.status == 422:
        assert isinstance(body, dict)
        locs = [tuple(str(p) for p in e["loc"]) for e in body["detail"]]
        assert case.loc in locs, locs
    if case.status == 405:
        assert response.headers["allow"], "a 405 says which methods the path serves"
    for path in LISTS:  # no accepted row breaks a list for everyone
        assert api.get(f"/api/v1{path}").status_code == 200, path


def test_a_validation_error_echoes_nan_and_surrogates_as_text(api: TestClient) -> None:
    """What the prober sent comes back readable: the error names the field and shows the input as text."""
    response = api.post("/api/v1/episodes", content=episode('"duration_s": NaN'), headers=JSON)
    assert response.status_code == 422
    error = response.json()["detail"][0]
    assert error["loc"] == ["body", "duration_s"] and error["input"] == "nan" and "finite" in error["msg"]
    body = '{"name": "x", "kind": "reach_t", "config": {"k": "\\ud800"}}'
    response = api.post("/api/v1/tasks", content=body.encode(), headers=JSON)
    error = response.json()["detail"][0]
    assert response.status_code == 422 and "lone surrogate" in error["msg"] and error["input"] == {"k": "\\ud800"}


def test_nested_configs_are_refused_before_any_row_is_written(api: TestClient) -> None:
    before = {path: api.get(f"/api/v1{path}").json()["count"] for path in ("/tasks", "/evaluations")}
    for path, body in (
        ("/tasks", f'{{"name": "deep2", "kind": "reach_t", "config": {nested(500)}}}'),
        ("/evaluations", f'{{"task_id": 1, "config": {nested(500)}}}'),
    ):
        response = api.post(f"/api/v1{path}", content=body, headers=JSON)
        assert response.status_code == 422
        assert f"deeper than {MAX_JSON_DEPTH} levels" in response.json()["detail"][0]["msg"]
    assert {path: api.get(f"/api/v1{path}").json()["count"] for path in before} == before


def test_every_stored_task_is_one_the_app_can_run(api: TestClient) -> None:
    """What the viser app does at start (TaskConfig of every task) works after any create or update."""
    created = api.post("/api/v1/tasks", json={"name": "plate reach", "kind": "reach_t", "config": {"object": "plate"}})
    assert created.status_code == 201, created.text
    task = created.json()
    assert task["config"]["kind"] == "reach_t" and task["config"]["time_limit_s"] == 10.0  # defaults filled in
    empty = api.post("/api/v1/tasks", json={"name": "paper push", "kind": "push_plate"}).json()
    assert TaskConfig.model_validate(empty["config"]) == paper_tasks()["push_plate"][0]
    refused = api.patch(f"/api/v1/tasks/{task['id']}", json={"config": {"nonsense": True}})
    assert refused.status_code == 422
    assert api.get(f"/api/v1/tasks/{task['id']}").json()["config"] == task["config"]
    round_trip = api.patch(f"/api/v1/tasks/{task['id']}", json={"config": {**task["config"], "time_limit_s": 12}})
    assert round_trip.status_code == 200 and round_trip.json()["config"]["time_limit_s"] == 12
    for row in api.get("/api/v1/tasks", params={"limit": 500}).json()["data"]:
        assert TaskConfig.model_validate(row["config"]).kind == row["kind"]


# --- pre-flight: estimated bytes against free disk and available memory, before anything is written


def _demos_job(db: Database, **config: object) -> int:
    with db.write() as s:
        job = Job(kind="generate_demos", config=GenerateDemosConfig(**config).model_dump(mode="json"))
        s.add(job)
        s.flush()
        return job.id


def _outcome(settings: Settings, db: Database, job_id: int) -> tuple[JobStatus, str, str]:
    with db.read() as s:
        row = s.get(Job, job_id)
        assert row is not None
        status, message = row.status, row.message
    return status, message, (checkpoint_folder(settings.data_dir, job_id).parent / "log.txt").read_text()


def test_a_demos_job_too_large_for_the_disk_fails_before_writing(settings: Settings, db: Database) -> None:
    """10000 episodes at 4096 x 4096 (tens of TB): the job fails naming the field and the limit, writes nothing."""
    job_id = _demos_job(db, task="reach_tr", episodes=10_000, resolution=[4096, 4096], parallel_render=False)
    assert Worker(settings, db, BUILTIN).run_one(job_id)
    status, message, _ = _outcome(settings, db, job_id)
    assert status is JobStatus.failed
    # One episode alone fits on most disks (then the count is at fault), not on a nearly full one.
    assert "config.episodes" in message or "config.resolution" in message, message
    assert "data folder" in message and "the limit is" in message
    assert not list(settings.data_dir.rglob("*.zarr*"))
    with db.read() as s:
        assert not s.scalars(select(Episode)).all()


def test_a_job_that_fits_the_machine_waits_for_the_memory_other_jobs_hold(
    settings: Settings, db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Memory held by other work at the start is a reason to wait, not to fail: the job starts once it is free."""
    reads = iter([0, 0, 0])  # nothing free for the first three looks, then what the machine has
    monkeypatch.setattr(preflight, "available_memory_bytes", lambda: next(reads, preflight.total_memory_bytes()))
    monkeypatch.setattr(preflight, "MEMORY_POLL_S", 0.05)
    job_id = _demos_job(db, task="reach_tr", episodes=1, render=False)
    assert Worker(settings, db, BUILTIN).run_one(job_id)
    status, message, log = _outcome(settings, db, job_id)
    assert status is JobStatus.succeeded, message
    assert "waiting for memory: config.resolution" not in log  # the field is named once, in the message
    assert "waiting for memory: rendering 0 cameras" in log and "the memory free now" in log
    assert "memory came free: starting" in log
    with db.read() as s:
        assert len(s.scalars(select(Episode)).all()) == 1


def test_a_job_refused_for_memory_that_never_comes_free_says_how_long_it_waited(
    settings: Settings, db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(preflight, "available_memory_bytes", lambda: 0)
    monkeypatch.setattr(preflight, "MEMORY_POLL_S", 0.05)
    monkeypatch.setattr(preflight, "MEMORY_WAIT_S", 0.3)
    job_id = _demos_job(db, task="reach_tr", episodes=1, render=False)
    assert Worker(settings, db, BUILTIN).run_one(job_id)
    status, message, _ = _outcome(settings, db, job_id)
    assert status is JobStatus.failed
    assert message.startswith("InvalidInputError: config.resolution: ") and "the memory free now" in message
    assert message.endswith("(waited 0.005 minutes for it)")
    with db.read() as s:
        assert not s.scalars(select(Episode)).all()
    assert not list(settings.data_dir.rglob("*.zarr*"))


def test_a_default_demos_job_passes_the_preflight(tmp_path: Path) -> None:
    """10 episodes at the cameras' 640 x 480 need about a gigabyte: no refusal on a working machine."""
    task = paper_tasks()["reach_tr"][0].model_dump(mode="json")
    preflight.check_generate_demos(GenerateDemosConfig(), task, tmp_path)


def test_descriptor_training_too_large_for_memory_is_refused_by_field() -> None:
    from ml.descriptors.config import DescriptorTrainingConfig

    for field, big in (
        ("crop_size", {"image_size": (4096, 4096), "crop_size": (4096, 4096)}),  # about 64 GB of activations
        ("non_matches_per_match", {"matches_per_pair": 100_000, "non_matches_per_match": 1000, "descriptor_dim": 256}),
    ):
        with pytest.raises(InvalidInputError) as refused:
            cfg = DescriptorTrainingConfig.model_validate(big).resolve()
            preflight.check_train_descriptors(cfg, frames=100, cameras=2, data_dir=Path("."))
        assert refused.value.field == f"config.{field}"
        assert "memory" in refused.value.message and "the limit is" in refused.value.message
    preflight.check_train_descriptors(DescriptorTrainingConfig().resolve(), frames=1000, cameras=2, data_dir=Path("."))


def test_policy_training_batches_too_large_for_memory_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    from ml.policies.config import PolicyTrainingConfig
    from ml.policies.representation_configs import DescriptorKeypoints, EndToEnd

    monkeypatch.setattr(preflight, "available_memory_bytes", preflight.total_memory_bytes)  # whatever else runs

    lstm = PolicyTrainingConfig(
        representation=EndToEnd(image_size=(640, 480)), policy="lstm", batch_size=64, sequence_length=1000
    ).resolve()
    with pytest.raises(InvalidInputError) as refused:
        preflight.check_train_policy(lstm, frames=1000, recorded=(640, 480), data_dir=Path("."))
    assert refused.value.field == "config.sequence_length"
    small = PolicyTrainingConfig(representation=DescriptorKeypoints(descriptor_mode="fixed")).resolve()
    preflight.check_train_policy(small, frames=5000, recorded=(320, 240), data_dir=Path("."))
    # Frames held as recorded (about 576 GB of them here): the refusal names the field that lowers them.
    many = PolicyTrainingConfig(representation=DescriptorKeypoints(descriptor_mode="dense")).resolve()
    with pytest.raises(InvalidInputError) as refused:
        preflight.check_train_policy(many, frames=1_000_000, recorded=(320, 240), data_dir=Path("."))
    assert refused.value.field == "config.max_episodes" and refused.value.message.endswith("lower max_episodes")


def test_an_evaluation_recording_too_large_for_the_disk_is_refused(tmp_path: Path) -> None:
    flat = {"representation": "dd_2d", "second_camera": "right"}  # as older policies stored their config
    nested = {"representation": {"kind": "e2e", "image_size": [4096, 4096]}}
    for policy, recorded in ((flat, (4096, 4096)), (nested, None)):
        with pytest.raises(InvalidInputError) as refused:
            preflight.check_evaluate(tmp_path, 10_000, "push_box", policy, recorded=recorded)
        assert refused.value.field == "config.rollouts" and "data folder" in refused.value.message
    preflight.check_evaluate(tmp_path, 50, "push_box", {"representation": "dd_2d"}, recorded=(320, 240))
