"""The CLI's flags come from the config models: their defaults, choices and help are the models' own."""

from __future__ import annotations

import typing

import pytest

from ml.policies.config import Representation
from server.cli.parser import build_parser
from server.cli_flags import DEMOS_FLAGS, EVAL_FLAGS, POLICY_FLAGS, model_args
from server.schemas.job_configs import EvaluateConfig, GenerateDemosConfig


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
    assert all(name in err for name in typing.get_args(Representation))


def test_help_shows_the_models_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"(default {EvaluateConfig().rollouts})" in text and "(default 1000)" in text
