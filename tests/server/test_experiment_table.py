"""`vmc experiment table1`: every cell of the paper's Table I as jobs, a resumed run reuses finished cells and
queues failed ones again, and the results page says what each cell gave and how it was made."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server.db.engine import Database
from server.db.models import Evaluation, Job, JobStatus, Task
from server.services import experiment_table as et
from server.services.experiment_runs import load_cells, reuse_or_submit
from server.settings import Settings
from tests.vmc_in_process import vmc

SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # rows only, no SQL of its own

META = {
    "command": "vmc experiment table1 --tasks reach_tr,push_box --methods gt_2d --seeds 2 --test-seed 2000",
    "commit": "abc1234",
    "date": "2026-01-02 03:04 UTC",
    "preset": "cpu",
    "demo_seed": 7,
    "seeds": [7, 8],
    "test_seed": 2000,
    "rollouts": 50,
    "machine_reference_ms": {"start": 61.5, "end": 63.25},
}


def _job(db: Database, kind: str, status: JobStatus, result: dict[str, Any] | None = None, error: str = "") -> int:
    with db.write() as s:
        job = Job(kind=kind, config={}, status=status, result=result, error=error or None)
        s.add(job)
        s.flush()
        return job.id


def _evaluation(db: Database, task: str, successes: int, rollouts: int, map_artifact: int | None) -> int:
    with db.write() as s:
        task_id = s.scalars(select(Task.id).where(Task.name == task)).one()
        evaluation = Evaluation(
            task_id=task_id,
            method="gt_2d/mlp",
            config={"seed": 2000, "success_map_png_artifact_id": map_artifact},
            rollout_count=rollouts,
            success_count=successes,
            success_rate=successes / rollouts if rollouts else None,
        )
        s.add(evaluation)
        s.flush()
        return evaluation.id


def _cell(db: Database, task: str, successes: int | None, map_artifact: int = 0) -> tuple[int, int]:
    """A train_policy job and its evaluate job (with shards and summary), succeeded or with a failed shard."""
    ok = JobStatus.succeeded
    policy = _job(db, "train_policy", ok, {"steps": 20000})
    if successes is None:  # the evaluation as its evaluate job created it, its summary failed with the shard
        evaluation_id = _evaluation(db, task, 0, 0, None)
        shard = _job(db, "evaluate_rollouts", JobStatus.failed, error="rollout crashed\ntraceback")
        summary = _job(db, "summarize_evaluation", JobStatus.failed, error=f"parent job {shard} failed")
    else:
        evaluation_id = _evaluation(db, task, successes, 50, map_artifact)
        shard, summary = _job(db, "evaluate_rollouts", ok), _job(db, "summarize_evaluation", ok)
    result = {"evaluation_id": evaluation_id, "shard_job_ids": [shard], "summary_job_id": summary}
    return policy, _job(db, "evaluate", ok, result)


@SQLITE
def test_the_page_shows_each_cell_beside_the_paper_and_how_it_was_made(db: Database) -> None:
    demos = _job(db, "generate_demos", JobStatus.succeeded, {"episodes": 50})
    plan = []
    for seed, successes, artifact in ((7, 48, 11), (8, 45, 12)):
        policy, evaluate = _cell(db, "reach_tr", successes, artifact)
        plan.append(("reach_tr", "gt_2d", seed, demos, policy, evaluate))
    policy, evaluate = _cell(db, "push_box", None)
    plan.append(("push_box", "gt_2d", 7, demos, policy, evaluate))

    runs = load_cells(db, plan)
    page = et.render_page(runs, ["reach_tr", "push_box"], ["gt_2d"], META)

    # Two seeds pooled: 93/100 with its Wilson interval, both success maps linked, the paper's 95.6 beside it.
    row = next(line for line in page.splitlines() if line.startswith("| GT 2D image coords"))
    cells = [c.strip() for c in row.split("|")[2:-1]]
    assert cells[0] == (
        "**93.0** [86.3-96.6] · 93/100 · 50 demos · [map s7](/api/v1/artifacts/11/download) · "
        "[map s8](/api/v1/artifacts/12/download) · paper 95.6"
    )
    assert cells[1] == "**failed** · paper 100.0"
    assert "| method | Reach T+R (`reach_tr`) | Push box (`push_box`) |" in page
    for text in (
        f"command: `{META['command']}`",
        "commit: `abc1234`",
        "2026-01-02 03:04 UTC",
        "demonstration seed: 7",
        "policy seeds: 7, 8",
        "test seed: 2000",
        "machine_reference_ms: 61.5 at start, 63.25 at end",
        "policy steps: each task's recipe, else the preset's",  # no --steps: each run's own count is listed
        "| push_box | gt_2d | lstm | 7 | 50 | 20000 | - |",  # the paper's policy type for push_box
        "rollout crashed",
    ):
        assert text in page, text
    assert "traceback" not in page  # an error's first line only


def test_an_unknown_task_or_method_is_refused_naming_the_flag() -> None:
    from server.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="reach_x"):
        et.parse_names("reach_t,reach_x", et.TASKS, "--tasks")
    assert et.parse_names(None, et.METHODS, "--methods") == list(et.METHODS)


def test_ground_truth_methods_record_no_images_and_push_box_trains_an_lstm() -> None:
    assert et.demos_config("reach_t", ["gt_3d", "gt_2d"], "cpu", 50, 0)["render"] is False
    assert et.demos_config("reach_t", ["gt_3d", "dd_2d"], "cpu", 50, 0)["render"] is True
    assert et.policy_config("push_box", "gt_3d", "cpu", 0, None, 50, 1, None)["policy"] == "lstm"
    assert et.policy_config("push_plate", "dd_2d", "paper", 0, None, 50, 1, 2)["policy"] == "mlp"


def test_each_task_trains_by_default_as_its_ground_truth_gate_was_met() -> None:
    """push_plate: 600 demonstrations to the time limit, 30 held out, a 2 x 512 MLP for 75k steps; reach_tr: a 2 x 512
    MLP for 60k steps; push_box: the LSTM for 30k steps; push_box and reach_tr: a fixed descriptor set. Flags given
    win; the paper preset keeps the paper's schedules."""
    from ml.policies.config import PolicyTrainingConfig

    plate = et.demos_config("push_plate", ["gt_3d"], "cpu", None, 0)
    assert (plate["episodes"], plate["to_time_limit"]) == (600, True)
    assert et.demos_config("push_plate", ["gt_3d"], "cpu", 20, 0)["episodes"] == 20
    assert "to_time_limit" not in et.demos_config("reach_t", ["gt_3d"], "cpu", None, 0)
    trained = PolicyTrainingConfig.model_validate(
        et.policy_config("push_plate", "gt_3d", "cpu", 0, None, None, 1, None)
    )
    assert (trained.steps, trained.lr_decay_every, trained.held_out_episodes) == (75_000, 15_000, 30)
    assert (trained.mlp_hidden, trained.mlp_dropout) == (512, 0.0)
    assert et.policy_config("push_plate", "gt_3d", "cpu", 0, 5000, 10, 1, None)["held_out_episodes"] == 9
    assert et.policy_config("push_plate", "gt_3d", "cpu", 0, 5000, None, 1, None)["steps"] == 5000
    box = PolicyTrainingConfig.model_validate(et.policy_config("push_box", "dd_2d", "cpu", 0, None, None, 1, 2))
    assert (box.policy, box.steps, box.lr_decay_every, box.held_out_episodes) == ("lstm", 30_000, 10_000, 2)
    assert box.method == "dd_2d[fixed]/lstm"  # the LSTM's windows: a fixed set
    assert box.descriptor_keypoints is not None and box.descriptor_keypoints.descriptor_job_id == 2
    reach_tr = PolicyTrainingConfig.model_validate(et.policy_config("reach_tr", "dd_2d", "cpu", 0, None, None, 1, 2))
    assert reach_tr.method == "dd_2d[fixed]/mlp"  # a fixed set, read by a 2 x 512 MLP without dropout for 60k steps
    assert (reach_tr.mlp_hidden, reach_tr.mlp_dropout, reach_tr.steps, reach_tr.lr_decay_every) == (
        512,
        0.0,
        60_000,
        15_000,
    )
    reach_t = PolicyTrainingConfig.model_validate(et.policy_config("reach_t", "dd_2d", "cpu", 0, None, None, 1, 2))
    assert reach_t.method == "dd_2d/mlp"  # no recipe: the optimized set
    gt_box = PolicyTrainingConfig.model_validate(et.policy_config("push_box", "gt_2d", "cpu", 0, None, None, 1, None))
    assert gt_box.method == "gt_2d/lstm" and gt_box.descriptor_keypoints is None  # no descriptor fields for gt
    paper_box = et.policy_config("push_box", "dd_2d", "paper", 0, None, None, 1, 2)
    assert PolicyTrainingConfig.model_validate(paper_box).method == "dd_2d/lstm"
    paper = PolicyTrainingConfig.model_validate(
        et.policy_config("push_plate", "gt_3d", "paper", 0, None, None, 1, None)
    )
    assert paper.steps == 75_000 and paper.lr_decay_every == 10_000


@SQLITE
def test_a_failed_job_is_queued_again_and_a_finished_one_reused(db: Database) -> None:
    demos = _job(db, "generate_demos", JobStatus.succeeded, {"episodes": 2})
    config = et.policy_config("reach_t", "gt_3d", "cpu", 0, 20, 2, demos, None)
    counts = {"reused": 0, "queued": 0}
    first = reuse_or_submit(db, "train_policy", config, [demos], counts)
    assert reuse_or_submit(db, "train_policy", config, [demos], counts) == first  # queued: on its way
    with db.write() as s:
        job = s.get(Job, first)
        assert job is not None
        job.status = JobStatus.failed
    again = reuse_or_submit(db, "train_policy", config, [demos], counts)
    assert again != first
    with db.write() as s:
        job = s.get(Job, again)
        assert job is not None
        job.status = JobStatus.succeeded
    assert reuse_or_submit(db, "train_policy", {**config, "seed": 1}, [demos], counts) not in (first, again)
    assert reuse_or_submit(db, "train_policy", config, [demos], counts) == again
    assert counts == {"reused": 2, "queued": 3}


@SQLITE
def test_a_finished_job_stored_with_the_flat_policy_config_of_older_versions_is_reused(db: Database) -> None:
    """Rows queued before representations were nested hold every field flat; they still count as the same cell."""
    from ml.policies.config import PolicyTrainingConfig

    demos = _job(db, "generate_demos", JobStatus.succeeded, {"episodes": 2})
    descriptors = _job(db, "train_descriptors", JobStatus.succeeded, {})
    config = et.policy_config("reach_t", "dd_2d", "cpu", 0, 20, 2, demos, descriptors)
    stored = PolicyTrainingConfig.model_validate(config).model_dump(mode="json")
    rep = stored.pop("representation")
    flat = {**stored, "representation": rep.pop("kind"), **rep}  # as older versions stored it
    flat.update(image_size=None, ae_pretrain_steps=1500, ae_masked=False, ae_finetune=False)  # unused, stored too
    with db.write() as s:
        row = Job(kind="train_policy", config=flat, status=JobStatus.succeeded)
        s.add(row)
        s.flush()
        old = row.id
    counts = {"reused": 0, "queued": 0}
    assert reuse_or_submit(db, "train_policy", config, [demos, descriptors], counts) == old
    assert counts == {"reused": 1, "queued": 0}


def _table1(settings: Settings, results: Path) -> dict[str, Any]:
    # Two reach tasks: their rollouts last 10 s of simulation, a push task's 20 s (the page is the same code).
    args = ["--tasks", "reach_t,reach_tr", "--methods", "gt_3d", "--seeds", "1", "--demos", "2"]
    args += ["--steps", "20", "--rollouts", "2", "--test-seed", "1500", "--shards", "1", "--results", str(results)]
    run = vmc(settings, "experiment", "table1", *args)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    summary: dict[str, Any] = json.loads(run.stdout.strip().splitlines()[-1])
    return summary


@pytest.mark.slow
@SQLITE
def test_table1_runs_every_cell_as_jobs_and_a_second_run_reuses_them(
    settings: Settings, db: Database, client: TestClient, tmp_path: Path
) -> None:
    page_path = tmp_path / "results" / "table1.md"
    first = _table1(settings, page_path)
    assert [(c["task"], c["method"], c["rollouts"]) for c in first["cells"]] == [
        ("reach_t", "gt_3d", 2),
        ("reach_tr", "gt_3d", 2),
    ]
    assert all(c["success_rate"] is not None and not c["errors"] for c in first["cells"])
    with db.read() as s:
        demos = s.scalars(select(Job).where(Job.kind == "generate_demos")).all()
        evaluations = s.scalars(select(Evaluation)).all()
        assert {j.config["render"] for j in demos} == {False}  # gt_3d needs no images
        assert {e.config["seed"] for e in evaluations} == {1500}
        policies = s.scalar(select(func.count()).select_from(Job).where(Job.kind == "train_policy"))
    assert policies == 2

    second = _table1(settings, page_path)
    assert second["jobs"] == {"reused": 6, "queued": 0}
    with db.read() as s:
        assert s.scalar(select(func.count()).select_from(Job).where(Job.kind == "train_policy")) == 2
    assert [c["evaluation_id"] for c in second["cells"]] == [c["evaluation_id"] for c in first["cells"]]

    page = page_path.read_text()
    row = next(line for line in page.splitlines() if line.startswith("| GT 3D points (`gt_3d`)"))
    assert row.count("paper 100.0") == 2 and row.count("2 demos") == 2
    assert "test seed: 1500" in page and "demonstration seed: 0" in page
    links = re.findall(r"\(/api/v1/artifacts/(\d+)/download\)", row)
    assert len(links) == 2
    for artifact_id in links:  # each cell's success map is served by the API
        response = client.get(f"/api/v1/artifacts/{artifact_id}/download")
        assert response.status_code == 200 and response.content.startswith(b"\x89PNG")


def test_table1_policy_seeds_start_at_the_demo_seed_unless_a_first_seed_is_given() -> None:
    from server.cli.experiment_commands import _policy_seeds, _table1_command
    from server.cli.parser import build_parser

    parse = build_parser().parse_args
    assert _policy_seeds(parse(["experiment", "table1", "--seeds", "2", "--demo-seed", "5"])) == [5, 6]
    added = parse(["experiment", "table1", "--seeds", "1", "--first-seed", "2"])  # a third seed beside 0 and 1
    assert _policy_seeds(added) == [2]
    command = _table1_command(added, ["reach_t"], ["gt_2d"])
    assert "--first-seed 2" in command and "--demo-seed 0" in command
