"""The CLI's flags come from the config models: their defaults, choices and help are the models' own; a device the
verbs cannot use is refused before they queue anything."""

from __future__ import annotations

import typing

import pytest
import torch
from sqlalchemy import select

from ml.policies.config import PolicyTrainingConfig
from ml.policies.representation_configs import KINDS, RepresentationKind
from server.cli.parser import build_parser
from server.cli_flags import DEMOS_FLAGS, EVAL_FLAGS, POLICY_FLAGS, model_args
from server.db.engine import Database
from server.db.models import Job, JobStatus
from server.jobs.catalogue import BUILTIN
from server.schemas.job_configs import EvaluateConfig, GenerateDemosConfig
from server.schemas.jobs import JobCreate
from server.services import jobs
from server.settings import Settings
from tests.vmc_in_process import vmc


def test_unset_flags_leave_the_models_defaults_and_set_ones_are_passed_on() -> None:
    parser = build_parser()
    args = parser.parse_args(["demos", "generate", "--task", "push_plate", "--no-render", "--resolution", "64", "48"])
    config = GenerateDemosConfig.model_validate(model_args(args, DEMOS_FLAGS))
    assert (config.task, config.render, config.resolution) == ("push_plate", False, (64, 48))
    assert (config.episodes, config.hold_after_done_s) == (GenerateDemosConfig().episodes, 2.0)
    args = parser.parse_args(["eval", "--policy-job", "7", "--no-record", "--precision", "int8"])
    assert model_args(args, EVAL_FLAGS) == {"policy_job_id": 7, "record": False, "precision": "int8"}
    assert EvaluateConfig.model_validate(model_args(args, EVAL_FLAGS)).rollouts == EvaluateConfig().rollouts
    args = parser.parse_args(["train", "policy", "--representation", "gt_3d", "--demos-job", "3"])
    assert model_args(args, POLICY_FLAGS) == {"representation": "gt_3d", "demos_job_id": 3}


def test_a_choice_outside_the_models_literal_is_refused_by_the_parser(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "policy", "--representation", "pixels"])
    err = capsys.readouterr().err
    assert "invalid choice: 'pixels'" in err
    assert all(name in err for name in typing.get_args(RepresentationKind))
    assert set(typing.get_args(RepresentationKind)) == set(KINDS)  # the flag's choices are the union's kinds


def test_a_representations_own_flag_reaches_it_and_is_refused_for_another() -> None:
    """`--descriptor-job` is a field of dd_2d / dd_3d: the flat flags nest into the representation they name."""
    parser = build_parser()
    args = parser.parse_args(["train", "policy", "--representation", "dd_3d", "--descriptor-job", "5"])
    config = PolicyTrainingConfig.model_validate(model_args(args, POLICY_FLAGS))
    assert config.descriptor_keypoints is not None and config.descriptor_keypoints.descriptor_job_id == 5
    assert config.representation.kind == "dd_3d"
    args = parser.parse_args(["train", "policy", "--representation", "gt_3d", "--descriptor-job", "5"])
    with pytest.raises(ValueError, match="descriptor_job_id goes with representation dd_2d / dd_3d, not 'gt_3d'"):
        PolicyTrainingConfig.model_validate(model_args(args, POLICY_FLAGS))


def test_help_shows_the_models_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"(default {EvaluateConfig().rollouts})" in text and "(default 1000)" in text


def test_the_verbs_that_run_networks_take_a_device() -> None:
    parser = build_parser()
    for verb in (["train", "descriptors"], ["train", "policy"], ["eval"]):
        assert parser.parse_args([*verb, "--device", "cuda:1"]).device == "cuda:1"
    assert parser.parse_args(["train", "ensemble", "--policy-jobs", "1,2", "--device", "cpu"]).device == "cpu"
    assert parser.parse_args(["bench", "policy", "--device", "cpu"]).device == "cpu"
    assert model_args(parser.parse_args(["eval", "--policy-job", "3"]), EVAL_FLAGS) == {"policy_job_id": 3}


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_device_this_machine_lacks_is_refused_before_anything_is_queued(
    settings: Settings, db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    with db.write() as s:
        kept = jobs.submit(s, JobCreate(kind="count", config={"steps": 2}), BUILTIN).id
    missing = "cuda:99" if torch.cuda.is_available() else "cuda"  # cuda itself on a machine without a GPU
    run = vmc(settings, "train", "policy", "--representation", "gt_3d", "--device", missing)
    assert run.returncode == 2, run.stderr
    assert f"vmc: error: --device: device '{missing}' is not available here" in run.stderr
    run = vmc(settings, "train", "descriptors", "--device", "tpu")
    assert run.returncode == 2 and "--device: device must be auto, cpu, cuda or cuda:N; got 'tpu'" in run.stderr
    run = vmc(settings, "bench", "descriptors", "--device", "cuda:99", "--no-store")
    assert run.returncode == 2 and "device 'cuda:99' is not available here" in run.stderr
    monkeypatch.setenv("VMC_DEVICE", "cuda:99")  # the setting, when the command names no device
    run = vmc(settings, "eval", "--policy-job", str(kept))
    assert run.returncode == 2 and "vmc: error: VMC_DEVICE: device 'cuda:99' is not available here" in run.stderr
    with db.read() as s:  # nothing queued, nothing lost
        rows = list(s.scalars(select(Job)))
    assert [(j.id, j.kind, j.status, j.config["steps"]) for j in rows] == [(kept, "count", JobStatus.queued, 2)]
