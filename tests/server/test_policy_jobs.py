"""Demonstrations -> policy training -> evaluation as dependent jobs run by real worker processes: the rollouts,
the success rate with its interval, the success map artifacts and the recorded rollouts."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Artifact, Episode, EpisodeSource, Evaluation, Job, JobStatus, Rollout
from server.jobs.catalogue import BUILTIN
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.settings import Settings
from sim.episode_reader import EpisodeReader
from tests.conftest import worker_env
from tests.vmc_in_process import Ran, vmc

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)]

FINISHED = (JobStatus.succeeded, JobStatus.failed, JobStatus.cancelled)


def _submit(db: Database, kind: str, config: dict[str, object], depends_on: list[int]) -> int:
    with db.write() as s:
        return jobs.submit(s, JobCreate(kind=kind, config=config, depends_on=depends_on), BUILTIN).id


def _wait_all(db: Database, timeout_s: float) -> list[Job]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with db.read() as s:
            rows = list(s.scalars(select(Job).order_by(Job.id)))
            s.expunge_all()
        if rows and all(j.status in FINISHED for j in rows):
            return rows
        time.sleep(0.5)
    raise AssertionError(f"jobs still running after {timeout_s} s: {[(j.id, j.kind, j.status) for j in rows]}")


def test_train_and_evaluate_a_policy_through_workers(settings: Settings, db: Database) -> None:
    demos = _submit(
        db,
        "generate_demos",
        {"task": "reach_tr", "episodes": 3, "seed": 7, "resolution": [64, 48], "hold_after_done_s": 0.5},
        [],
    )
    train = _submit(
        db,
        "train_policy",
        {"task": "reach_tr", "representation": "gt_2d", "steps": 40, "demos_job_id": demos, "held_out_episodes": 1},
        [demos],
    )
    evaluate = _submit(db, "evaluate", {"policy_job_id": train, "rollouts": 3, "shards": 2}, [train])
    workers = [
        subprocess.Popen(
            [sys.executable, "-m", "server.cli", "worker"],
            env=worker_env(settings),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for _ in range(2)
    ]
    try:
        finished = _wait_all(db, timeout_s=600)
    finally:
        for w in workers:
            w.terminate()
        for w in workers:
            w.wait(timeout=60)
    by_kind = {j.kind: j for j in finished}
    assert all(j.status is JobStatus.succeeded for j in finished), [(j.kind, j.error) for j in finished]
    assert [j.kind for j in finished].count("evaluate_rollouts") == 2
    assert by_kind["evaluate"].id == evaluate
    evaluation_id = by_kind["evaluate"].result["evaluation_id"]  # type: ignore[index]
    assert by_kind["train_policy"].result["train_episode_ids"] == [1, 2]  # type: ignore[index]

    with db.read() as s:
        evaluation = s.get(Evaluation, evaluation_id)
        assert evaluation is not None
        rollouts = list(s.scalars(select(Rollout).where(Rollout.evaluation_id == evaluation_id)))
        artifacts = list(s.scalars(select(Artifact).where(Artifact.kind == "success_map")))
        recorded = list(s.scalars(select(Episode).where(Episode.source == EpisodeSource.policy)))
        assert sorted(r.index for r in rollouts) == [0, 1, 2]
        assert evaluation.rollout_count == 3 and evaluation.success_rate is not None
        low, high = evaluation.config["ci95"]
        assert 0.0 <= low <= evaluation.success_rate <= high <= 1.0
        assert evaluation.method == "gt_2d/mlp" and evaluation.config["status"] == "done"
        by_format = {a.meta["format"]: settings.data_dir / a.path for a in artifacts}
        episode_paths = [settings.data_dir / e.store_path for e in recorded]
        rollout_episodes = {r.episode_id for r in rollouts}
    data = json.loads(by_format["json"].read_text())
    assert len(data["points"]) == 3 and len(data["train"]) == 2
    assert {p["rollout_id"] for p in data["points"]} == {r.id for r in rollouts}
    assert by_format["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Every rollout was recorded for replay, with the policy's keypoints.
    assert len(episode_paths) == 3 and rollout_episodes == {e.id for e in recorded}
    reader = EpisodeReader(episode_paths[0])
    assert reader.array("policy/keypoints").shape == (len(reader), 16, 2)
    assert reader.attrs["source"] == "rollout"
    # A shard started again (its worker died after the rollouts) has nothing left to do.
    from server.services.policy_evaluations import shard_plan

    for shard in (0, 1):
        plan = shard_plan(db, settings.data_dir, evaluation_id, shard, 2)
        assert plan.todo == [] and plan.done == len(range(shard, 3, 2))


def test_experiment_compare_prints_and_stores_a_table(settings: Settings, db: Database) -> None:
    methods = "gt_2d,gt_3d,gt_2d:noise.enabled=false"
    args = ["--task", "reach_tr", "--demos", "3", "--methods", methods, "--steps", "20", "--rollouts", "2"]
    run = vmc(settings, "experiment", "compare", *args, "--shards", "1")
    assert run.returncode == 0, run.stdout[-3000:]
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert [r["representation"] for r in summary["rows"]] == ["gt_2d", "gt_3d", "gt_2d"]
    assert [r["method"] for r in summary["rows"]] == ["gt_2d/mlp", "gt_3d/mlp", "gt_2d[no-noise]/mlp"]
    assert summary["rows"][2]["noise"] is False
    assert all(r["rollouts"] == 2 and r["success_rate"] is not None and not r["errors"] for r in summary["rows"])
    assert "| gt_2d/mlp |" in run.stdout and "| gt_3d/mlp |" in run.stdout
    stored = {k: Path(v) for k, v in summary["stored"]["paths"].items()}
    assert json.loads(stored["json"].read_text())["rows"] == summary["rows"]
    with db.read() as s:
        kinds = sorted(a.kind for a in s.scalars(select(Artifact).where(Artifact.kind == "comparison")))
    assert kinds == ["comparison", "comparison"]


def test_evaluating_a_cancelled_policy_job_is_refused_before_anything_is_queued(
    settings: Settings, db: Database, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.cli.main import main

    train = _submit(db, "train_policy", {"task": "reach_tr", "representation": "gt_2d", "steps": 40}, [])
    with db.write() as s:
        jobs.cancel(s, train)
    argv = ["--data-dir", str(settings.data_dir), "--database-url", settings.resolved_database_url]
    assert main(["eval", "--policy-job", str(train), *argv]) == 2
    assert f"parent job {train} is cancelled" in capsys.readouterr().err
    with db.read() as s:
        assert [j.kind for j in s.scalars(select(Job))] == ["train_policy"]


def _vmc(settings: Settings, *args: str) -> Ran:
    return vmc(settings, *args)


def test_an_ensemble_of_policy_seeds_trains_and_evaluates_from_the_command_line(
    settings: Settings, db: Database
) -> None:
    demos = _vmc(settings, "demos", "generate", "--episodes", "3", "--seed", "7", "--resolution", "64", "48")
    assert demos.returncode == 0, demos.stderr[-3000:]
    # Recorded as every verb runs work: a job of its own, which the dashboard lists like any other.
    recorded = json.loads(demos.stdout.strip().splitlines()[-1])
    assert recorded["status"] == "succeeded" and len(recorded["result"]["episode_ids"]) == 3
    with db.read() as s:
        demos_job = s.get(Job, recorded["job"])
        assert demos_job is not None and demos_job.kind == "generate_demos" and demos_job.config["seed"] == 7
    policy_args = ["--representation", "gt_2d", "--steps", "20", "--set", "held_out_episodes=1"]
    trained = _vmc(settings, "train", "policy", *policy_args, "--seed", "3", "--ensemble", "2")
    assert trained.returncode == 0, trained.stdout[-3000:] + trained.stderr[-3000:]
    *members, ensemble = [json.loads(line) for line in trained.stdout.strip().splitlines()[-3:]]
    assert [m["result"]["seed"] for m in members] == [3, 4]
    assert ensemble["result"]["method"] == "gt_2d[ensemble-2]/mlp"
    assert [m["policy_job_id"] for m in ensemble["result"]["members"]] == [m["job"] for m in members]

    evaluated = _vmc(settings, "eval", "--policy-job", str(ensemble["job"]), "--rollouts", "2", "--shards", "1")
    assert evaluated.returncode == 0, evaluated.stdout[-3000:] + evaluated.stderr[-3000:]
    summary = json.loads(evaluated.stdout.strip().splitlines()[-1])["summary"]
    assert summary["rollouts"] == 2
    with db.read() as s:
        evaluation = s.get(Evaluation, summary["evaluation_id"])
        assert evaluation is not None and evaluation.method == "gt_2d[ensemble-2]/mlp"
        assert evaluation.rollout_count == 2
        assert evaluation.config["train_episode_ids"] == members[0]["result"]["train_episode_ids"]

    # Members that do not see the same inputs are refused, and the failed job says why.
    other = _vmc(settings, "train", "policy", *policy_args, "--set", "camera=right")
    other_job = json.loads(other.stdout.strip().splitlines()[-1])["job"]
    mixed = _vmc(settings, "train", "ensemble", "--policy-jobs", f"{members[0]['job']},{other_job}")
    assert mixed.returncode == 1
    assert "in its camera" in json.loads(mixed.stdout.strip().splitlines()[-1])["error"]
    single = _vmc(settings, "train", "ensemble", "--policy-jobs", str(other_job))
    assert single.returncode != 0 and "at least 2" in single.stderr


def test_an_int8_evaluation_runs_the_descriptor_copy_written_beside_the_policy(
    settings: Settings, db: Database
) -> None:
    from server.bench.heatmap_click import register_untrained_model

    demos = _vmc(settings, "demos", "generate", "--episodes", "2", "--seed", "7", "--resolution", "64", "48")
    assert demos.returncode == 0, demos.stderr[-3000:]
    _, descriptor_job = register_untrained_model(db, settings.data_dir, [1, 2])
    trained = _vmc(
        settings, "train", "policy", "--representation", "dd_2d", "--descriptor-job", str(descriptor_job),
        "--steps", "5", "--set", "held_out_episodes=0",
    )  # fmt: skip
    assert trained.returncode == 0, trained.stdout[-3000:] + trained.stderr[-3000:]
    policy_job = json.loads(trained.stdout.strip().splitlines()[-1])["job"]
    assert (settings.data_dir / "jobs" / str(policy_job) / "descriptor_int8.onnx").is_file()

    evaluated = _vmc(
        settings, "eval", "--policy-job", str(policy_job), "--rollouts", "1", "--shards", "1", "--precision", "int8"
    )
    assert evaluated.returncode == 0, evaluated.stdout[-3000:] + evaluated.stderr[-3000:]
    summary = json.loads(evaluated.stdout.strip().splitlines()[-1])["summary"]
    with db.read() as s:
        evaluation = s.get(Evaluation, summary["evaluation_id"])
        assert evaluation is not None and evaluation.rollout_count == 1
        assert evaluation.method == "dd_2d/mlp[int8]" and evaluation.config["precision"] == "int8"

    # A policy without a frozen descriptor network cannot run one in int8: refused before any rollout is queued.
    gt = _vmc(settings, "train", "policy", "--representation", "gt_2d", "--steps", "5", "--set", "held_out_episodes=0")
    gt_job = json.loads(gt.stdout.strip().splitlines()[-1])["job"]
    refused = _vmc(settings, "eval", "--policy-job", str(gt_job), "--rollouts", "1", "--precision", "int8")
    assert refused.returncode == 1
    assert "this policy has none" in json.loads(refused.stdout.strip().splitlines()[-1])["failed"][0]
    with db.read() as s:
        assert len(list(s.scalars(select(Job).where(Job.kind == "evaluate_rollouts")))) == 1  # the first eval's
