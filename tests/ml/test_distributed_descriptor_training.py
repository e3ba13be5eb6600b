"""Descriptor training over two processes (torchrun, gloo on the CPU): two ranks with half the batch each take the
steps one process with the whole batch takes, a checkpoint resumes with the other world size at its step, and a
batch that does not split over the processes is refused before anything runs."""

from __future__ import annotations

import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from ml.descriptors.config import DescriptorTrainingConfig
from ml.descriptors.distributed import train_descriptors_on_ranks
from ml.descriptors.model import load_descriptor_model
from ml.descriptors.training import check_resume, train_descriptors
from ml.distributed import Ranks
from ml.distributed_run import read_checkpoint
from ml.training_loop import TrainingHooks

pytestmark = pytest.mark.usefixtures("one_thread")  # the runs compared sum in the same order

STEPS = 20
CHECKPOINT_AT = 10
COMPARED = (
    "loss",
    "match_loss",
    "masked_non_match_loss",
    "background_non_match_loss",
    "fraction_hard_masked",
    "fraction_hard_background",
    "lr",
)


def tiny(**overrides: Any) -> DescriptorTrainingConfig:
    base: dict[str, Any] = {
        "image_size": (40, 30),
        "backbone": "resnet18",
        "output_stride": 32,
        "pretrained": "none",
        "matches_per_pair": 100,
        "non_matches_per_match": 20,
        "steps": STEPS,
        "batch_size": 2,
        "checkpoint_every": CHECKPOINT_AT,
        "margin": 4.0,  # at 40 x 30 the untrained descriptors lie further apart than 0.5: no hard non-matches
    }
    return DescriptorTrainingConfig(**{**base, **overrides})


@dataclass
class Run:
    """What a run reported: metrics by step, checkpoint files by step, the summary."""

    metrics: dict[int, dict[str, float]] = field(default_factory=dict)
    checkpoints: dict[int, Path] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)


def on_two_ranks(episodes: list[Path], folder: Path, resume: Path | None = None) -> Run:
    run = Run()

    def keep(step: int, path: Path) -> None:
        run.checkpoints[step] = folder / f"kept_{step}.pkl"
        os.replace(path, run.checkpoints[step])

    hooks = TrainingHooks(on_metrics=lambda step, m: run.metrics.__setitem__(step, m))
    run.summary = train_descriptors_on_ranks(
        tiny(nproc_per_node=2),
        episodes,
        [],
        folder / "out",
        folder,
        folder / "ranks",
        device_type="cpu",
        resume=resume,
        hooks=hooks,
        keep_checkpoint=keep,
    )
    return run


def in_one_process(episodes: list[Path], folder: Path, resume: dict[str, Any] | None = None) -> Run:
    run = Run()

    def save_state(step: int, state: dict[str, Any]) -> None:
        run.checkpoints[step] = folder / f"kept_{step}.pkl"
        with open(run.checkpoints[step], "wb") as f:  # the job context's format
            pickle.dump({"step": step, "state": state}, f)

    hooks = TrainingHooks(on_metrics=lambda step, m: run.metrics.__setitem__(step, m), save_state=save_state)
    run.summary = train_descriptors(tiny(), episodes, [], folder / "out", resume=resume, hooks=hooks, device="cpu")
    return run


@pytest.fixture(scope="module")
def two_ranks(reach_episodes: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Run:
    return on_two_ranks(reach_episodes, tmp_path_factory.mktemp("two_ranks"))


@pytest.fixture(scope="module")
def one_process(reach_episodes: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Run:
    return in_one_process(reach_episodes, tmp_path_factory.mktemp("one_process"))


def assert_same_steps(a: Run, b: Run, steps: range) -> None:
    """`a` took exactly `steps`, and the same ones as `b` did."""
    assert sorted(a.metrics) == list(steps)
    for name in COMPARED:
        got = np.array([a.metrics[i][name] for i in steps])
        want = np.array([b.metrics[i][name] for i in steps])
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7, err_msg=name)


def test_two_ranks_with_half_the_batch_take_the_steps_of_one_process(two_ranks: Run, one_process: Run) -> None:
    assert_same_steps(two_ranks, one_process, range(STEPS))
    losses = [one_process.metrics[i]["loss"] for i in range(STEPS)]
    assert len(set(losses)) == STEPS and 0 < one_process.metrics[0]["fraction_hard_background"] < 1
    a = load_descriptor_model(Path(two_ranks.summary["model_path"])).net.state_dict()
    b = load_descriptor_model(Path(one_process.summary["model_path"])).net.state_dict()
    for key in b:  # weights, and the BatchNorm statistics merged over the ranks
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-6, msg=key)
    assert two_ranks.summary["steps"] == STEPS


def test_a_two_rank_checkpoint_resumes_in_one_process_at_its_step(
    two_ranks: Run, one_process: Run, reach_episodes: list[Path], tmp_path: Path
) -> None:
    state = read_checkpoint(two_ranks.checkpoints[CHECKPOINT_AT])
    assert state["step"] == CHECKPOINT_AT and state["batch_size"] == 2
    resumed = in_one_process(reach_episodes, tmp_path, resume=state)
    assert_same_steps(resumed, two_ranks, range(CHECKPOINT_AT, STEPS))


def test_a_one_process_checkpoint_resumes_on_two_ranks_at_its_step(
    one_process: Run, reach_episodes: list[Path], tmp_path: Path
) -> None:
    resumed = on_two_ranks(reach_episodes, tmp_path, resume=one_process.checkpoints[CHECKPOINT_AT])
    assert_same_steps(resumed, one_process, range(CHECKPOINT_AT, STEPS))


def test_each_rank_takes_an_equal_contiguous_share_of_the_batch() -> None:
    shares = [Ranks(rank, 4).share(8) for rank in range(4)]
    assert [list(s) for s in shares] == [[0, 1], [2, 3], [4, 5], [6, 7]]


def test_a_batch_that_does_not_split_over_the_processes_is_refused() -> None:
    with pytest.raises(ValidationError, match="batch_size 3 is not divisible by the world size 2"):
        DescriptorTrainingConfig(batch_size=3, nproc_per_node=2)
    with pytest.raises(ValidationError, match="not divisible by the world size 4"):
        DescriptorTrainingConfig(batch_size=2, nproc_per_node=2, nnodes=2, master_addr="10.0.0.1")
    with pytest.raises(ValidationError, match="needs master_addr"):
        DescriptorTrainingConfig(batch_size=4, nproc_per_node=2, nnodes=2)
    assert DescriptorTrainingConfig(batch_size=4, nproc_per_node=2).world_size == 2


def test_a_checkpoint_continues_only_its_global_batch() -> None:
    with pytest.raises(ValueError, match="trained with batch_size 2; this run asks for 4"):
        check_resume({"step": 10, "batch_size": 2}, tiny(batch_size=4))
    with pytest.raises(ValueError, match="trained with batch_size 1"):  # written before batches had more pairs
        check_resume({"step": 10}, tiny(batch_size=2))
