"""Job kinds are typed objects listed in a catalogue handed to the API and the workers; results are typed."""

from __future__ import annotations

from fastapi.testclient import TestClient
from pydantic import BaseModel, ConfigDict

from server.api.app import create_app
from server.db.engine import Database
from server.jobs.catalogue import BUILTIN
from server.jobs.count import CountResult
from server.queue.context import JobContext
from server.queue.kinds import JobCatalogue, JobKind, JobResult
from server.queue.worker import Worker
from server.settings import Settings


class EchoConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    word: str = "hello"


class EchoResult(JobResult):
    echoed: str


def echo(config: EchoConfig, ctx: JobContext) -> EchoResult:
    with ctx.queue_jobs() as submit:
        child = submit("count", {"steps": 1}, [ctx.job_id])
    ctx.log(f"queued {child}")
    return EchoResult(echoed=config.word * 2)


def untyped(config: EchoConfig, ctx: JobContext) -> EchoResult:
    return {"echoed": config.word}  # type: ignore[return-value]


ECHO = JobKind("echo", EchoConfig, EchoResult, echo, "Say it twice.")
UNTYPED = JobKind("untyped", EchoConfig, EchoResult, untyped, "Returns a dict, not its result model.")
CATALOGUE = JobCatalogue([*BUILTIN.kinds, ECHO, UNTYPED])


def test_every_builtin_kind_declares_its_result_and_the_api_lists_both_schemas(client: TestClient) -> None:
    listed = {k["name"]: k for k in client.get("/api/v1/job-kinds").json()}
    assert set(listed) == {k.name for k in BUILTIN.kinds}
    assert "evaluate" in listed and "summarize_evaluation" in listed
    for kind in BUILTIN.kinds:
        assert issubclass(kind.result_model, JobResult)
        assert listed[kind.name]["result_schema"]["title"] == kind.result_model.__name__
    assert "policy_artifact_id" in listed["train_policy"]["result_schema"]["properties"]


def test_a_kind_listed_twice_is_refused() -> None:
    try:
        JobCatalogue([ECHO, ECHO])
    except ValueError as exc:
        assert "listed twice" in str(exc)
    else:
        raise AssertionError("a catalogue took the same kind twice")


def test_an_app_and_a_worker_run_the_kinds_of_the_catalogue_they_are_handed(settings: Settings) -> None:
    with TestClient(create_app(settings)) as builtin:
        refused = builtin.post("/api/v1/jobs", json={"kind": "echo"})
        assert refused.status_code == 422 and "unknown job kind 'echo'" in refused.text
    with TestClient(create_app(settings, catalogue=CATALOGUE)) as client:
        db: Database = client.app.state.db  # type: ignore[attr-defined]
        job = client.post("/api/v1/jobs", json={"kind": "echo", "config": {"word": "ab"}, "priority": 7}).json()
        assert Worker(settings, db, CATALOGUE).run_one(job["id"])
        done = client.get(f"/api/v1/jobs/{job['id']}").json()
        assert done["status"] == "succeeded" and done["result"] == {"echoed": "abab"}
        # The handler queued a child through its context, checked against the same catalogue, at its own priority.
        children = client.get("/api/v1/jobs", params={"kind": "count"}).json()["data"]
        assert [(c["depends_on"], c["priority"]) for c in children] == [([job["id"]], 7)]
        assert Worker(settings, db, CATALOGUE).run_one(children[0]["id"])
        counted = client.get(f"/api/v1/jobs/{children[0]['id']}").json()
        assert BUILTIN.get("count").parse_result(counted["result"]) == CountResult(counted=1, resumed_from=0)


def test_a_handler_that_returns_something_else_than_its_result_model_fails_its_job(settings: Settings) -> None:
    with TestClient(create_app(settings, catalogue=CATALOGUE)) as client:
        db: Database = client.app.state.db  # type: ignore[attr-defined]
        job = client.post("/api/v1/jobs", json={"kind": "untyped", "config": {}}).json()
        assert Worker(settings, db, CATALOGUE).run_one(job["id"])
        failed = client.get(f"/api/v1/jobs/{job['id']}").json()
        assert failed["status"] == "failed" and failed["result"] is None
        assert "returned dict, not EchoResult" in failed["message"]
