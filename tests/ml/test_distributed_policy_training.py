"""Policy training over two processes (torchrun, gloo on the CPU), for the representations trained on images: two
ranks with half the batch each take the steps one process with the whole batch takes (dropout, noise and keypoint
noise included, the LSTM's windows too; ResNet-34's BatchNorms normalise with the whole batch's statistics), a
two-rank checkpoint resumes in one process at its step, a killed rank fails the run naming it instead of hanging,
and a world size the representation or the batch cannot take is refused before anything runs."""

from __future__ import annotations

import os
import pickle
import re
import signal
import socket
import threading
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from pydantic import ValidationError

from ml.distributed import RankGroup, Ranks
from ml.distributed_rank import exit_rank
from ml.distributed_run import RankFailedError, read_checkpoint
from ml.policies.builders import make_net, make_representation
from ml.policies.config import PolicyTrainingConfig
from ml.policies.data import RGB, PolicyDataset, load_policy_episode
from ml.policies.distributed import train_policy_on_ranks
from ml.policies.fitting import Fitter, Parts, fit_normalization
from ml.policies.runtime import load_policy_model
from ml.policies.training import load_policy_data, seeded, train_policy
from ml.split_batch import split_over_ranks
from ml.training_loop import TrainingHooks

pytestmark = pytest.mark.usefixtures("one_thread")  # the runs compared sum in the same order

STEPS = 20
CHECKPOINT_AT = 10
NO_HANG_S = 90.0  # far more than torchrun's agent needs to notice a dead rank and stop the other


def tiny(**overrides: Any) -> PolicyTrainingConfig:
    """e2e on 32 x 24 images, a narrow MLP with dropout, hand and keypoint noise; held-out loss every 2 steps."""
    base: dict[str, Any] = {
        "representation": {"kind": "e2e", "keypoints": 4, "image_size": (32, 24)},
        "mlp_hidden": 16,
        "lr": 1e-4,
        "steps": STEPS,
        "batch_size": 4,
        "checkpoint_every": CHECKPOINT_AT,
        "eval_every": 2,
        "noise": {"keypoints_px": 1.0},
        "device": "cpu",
    }
    return PolicyTrainingConfig.model_validate({**base, **overrides})


@dataclass
class Run:
    """What a run reported: metrics by step, checkpoint files by step, log lines, the summary."""

    metrics: dict[int, dict[str, float]] = field(default_factory=dict)
    checkpoints: dict[int, Path] = field(default_factory=dict)
    logs: list[str] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)

    def hooks(self, **more: Any) -> TrainingHooks:
        return TrainingHooks(on_metrics=self.metrics.__setitem__, log=self.logs.append, **more)


def on_two_ranks(config: PolicyTrainingConfig, episodes: list[Path], folder: Path, resume: Path | None = None) -> Run:
    run = Run()

    def keep(step: int, path: Path) -> None:
        run.checkpoints[step] = folder / f"kept_{step}.pkl"
        os.replace(path, run.checkpoints[step])

    config = PolicyTrainingConfig.model_validate({**config.model_dump(mode="json"), "nproc_per_node": 2})
    run.summary = train_policy_on_ranks(
        config,
        episodes[:1],
        episodes[1:],
        folder / "out",
        folder,
        folder / "ranks",
        device_type="cpu",
        resume=resume,
        hooks=run.hooks(),
        keep_checkpoint=keep,
    )
    return run


def in_one_process(
    config: PolicyTrainingConfig, episodes: list[Path], folder: Path, resume: dict[str, Any] | None = None
) -> Run:
    run = Run()

    def save_state(step: int, state: dict[str, Any]) -> None:
        run.checkpoints[step] = folder / f"kept_{step}.pkl"
        with open(run.checkpoints[step], "wb") as f:  # the job context's format
            pickle.dump({"step": step, "state": state}, f)

    hooks = run.hooks(save_state=save_state)
    run.summary = train_policy(config, episodes[:1], episodes[1:], folder / "out", resume=resume, hooks=hooks)
    return run


@pytest.fixture(scope="module")
def two_ranks(reach_episodes: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Run:
    return on_two_ranks(tiny(), reach_episodes, tmp_path_factory.mktemp("two_ranks"))


@pytest.fixture(scope="module")
def one_process(reach_episodes: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Run:
    return in_one_process(tiny(), reach_episodes, tmp_path_factory.mktemp("one_process"))


def held_out_losses(run: Run, steps: range) -> dict[int, float]:
    return {i: run.metrics[i]["held_out_loss"] for i in steps if "held_out_loss" in run.metrics[i]}


def assert_same_steps(a: Run, b: Run, steps: range) -> None:
    """`a` took exactly `steps`, and the same ones as `b` did: the held-out loss every 2 steps, the training loss
    and learning rate where logged."""
    assert sorted(a.metrics) == list(steps)
    got, want = held_out_losses(a, steps), held_out_losses(b, steps)
    assert sorted(got) == sorted(want) and len(got) >= len(steps) // 2
    np.testing.assert_allclose([got[i] for i in sorted(got)], [want[i] for i in sorted(got)], rtol=1e-5, atol=1e-7)
    # The logged loss is the mean of the last steps this process took: a resumed run's starts at the checkpoint.
    for name in ("loss", "lr", "progress") if steps.start == 0 else ("lr", "progress"):
        logged = [i for i in steps if name in b.metrics[i]]
        assert logged == [i for i in steps if name in a.metrics[i]], name
        np.testing.assert_allclose(
            [a.metrics[i][name] for i in logged], [b.metrics[i][name] for i in logged], rtol=1e-5, err_msg=name
        )


def assert_same_policy(a: Run, b: Run, held_out: Path) -> None:
    """The two runs saved the same policy, to float rounding: the same weights, but for convolution biases where
    the loss does not see them, and the same z on every frame of the `held_out` episode.

    A convolution's bias adds a constant to a channel; replicate padding keeps a constant channel constant, a ReLU
    passes it where the channel is active everywhere, and the spatial softmax ignores a per-channel constant. Such a
    bias gets a gradient of float rounding alone, which RMSprop and Adam scale up to full steps of either sign."""
    one = load_policy_model(Path(a.summary["model_path"]))
    other = load_policy_model(Path(b.summary["model_path"]))
    conv_biases = {f"{n}.bias" for n, m in one.representation.named_modules() if isinstance(m, torch.nn.Conv2d)}
    for part in ("representation", "net"):
        mine, theirs = getattr(one, part).state_dict(), getattr(other, part).state_dict()
        assert sorted(mine) == sorted(theirs)
        for key in theirs:
            if not (part == "representation" and key in conv_biases):
                torch.testing.assert_close(mine[key], theirs[key], rtol=1e-4, atol=1e-6, msg=f"{part}.{key}")
    for name, (mean, std) in other.normalization.stats.items():  # of z, computed with the encoder's weights
        np.testing.assert_allclose(one.normalization.stats[name][0], mean, rtol=1e-5, atol=1e-7, err_msg=name)
        np.testing.assert_allclose(one.normalization.stats[name][1], std, rtol=1e-5, atol=1e-7, err_msg=name)
    camera = one.camera
    frames = PolicyDataset([load_policy_episode(held_out, None, {RGB}, (camera.width, camera.height))])
    with torch.no_grad():
        batch = frames.features(np.arange(len(frames)))
        torch.testing.assert_close(one.representation(batch), other.representation(batch), rtol=1e-5, atol=1e-6)


def test_two_e2e_ranks_with_half_the_batch_take_the_steps_of_one_process(
    two_ranks: Run, one_process: Run, reach_episodes: list[Path]
) -> None:
    assert_same_steps(two_ranks, one_process, range(STEPS))
    losses = list(held_out_losses(one_process, range(STEPS)).values())
    assert len(set(losses)) == len(losses)  # the weights moved at every step compared
    assert_same_policy(two_ranks, one_process, reach_episodes[1])
    assert two_ranks.summary["final_loss"] == pytest.approx(one_process.summary["final_loss"], rel=1e-5)
    assert two_ranks.summary["steps"] == STEPS and two_ranks.summary["method"] == "e2e[keypoint-noise-1px]/mlp"
    assert sorted(two_ranks.checkpoints) == [CHECKPOINT_AT]  # rank 0's, taken over by the caller
    assert any(re.fullmatch(r"2 ranks: rank 0 on .*; rank 1 on .*, pid \d+, cpu", line) for line in two_ranks.logs)
    assert any(line.startswith("loaded ") for line in two_ranks.logs)  # by the starter, once for both ranks


def test_a_two_rank_checkpoint_resumes_in_one_process_at_its_step(
    two_ranks: Run, reach_episodes: list[Path], tmp_path: Path
) -> None:
    state = read_checkpoint(two_ranks.checkpoints[CHECKPOINT_AT])
    assert state["step"] == CHECKPOINT_AT
    resumed = in_one_process(tiny(), reach_episodes, tmp_path, resume=state)
    assert "resumed policy training at step 10" in resumed.logs
    assert_same_steps(resumed, two_ranks, range(CHECKPOINT_AT, STEPS))
    assert_same_policy(resumed, two_ranks, reach_episodes[1])


def test_an_lstm_over_two_ranks_takes_the_steps_of_one_process(reach_episodes: list[Path], tmp_path: Path) -> None:
    """The recurrent policy on e2e features: each rank unrolls half the step's windows, the losses masked over the
    windows' padding are averaged as one process averages them."""
    config = tiny(policy="lstm", steps=8, checkpoint_every=100, sequence_length=4)
    two = on_two_ranks(config, reach_episodes, tmp_path / "two")
    one = in_one_process(config, reach_episodes, tmp_path / "one")
    assert_same_steps(two, one, range(8))
    losses = list(held_out_losses(one, range(8)).values())
    assert len(set(losses)) == len(losses)  # it learned at every step compared
    assert two.summary["method"] == one.summary["method"] and "lstm" in one.summary["method"]


def test_the_autoencoder_pre_trains_and_fine_tunes_over_two_ranks_as_in_one_process(
    reach_episodes: list[Path], tmp_path: Path
) -> None:
    """ae: the masked reconstruction pre-training (a weighted mean over the batch's pixels) and the policy
    training that fine-tunes its encoder take one process's steps on two ranks."""
    representation = {
        "kind": "ae",
        "keypoints": 4,
        "image_size": (32, 24),
        "ae_pretrain_steps": 25,
        "ae_masked": True,
        "ae_finetune": True,
    }
    config = tiny(representation=representation, steps=6, eval_every=1, checkpoint_every=1000)
    two = on_two_ranks(config, reach_episodes, tmp_path / "two")
    one = in_one_process(config, reach_episodes, tmp_path / "one")
    assert "ae_loss" in one.metrics[24]  # the pre-training's one report (every 25 steps), before the policy's
    assert sorted(two.metrics) == sorted(one.metrics) == [0, 1, 2, 3, 4, 5, 24]
    for step, metrics in one.metrics.items():
        assert sorted(two.metrics[step]) == sorted(metrics), step
        for name, value in metrics.items():
            assert two.metrics[step][name] == pytest.approx(value, rel=1e-5), (step, name)
    assert_same_policy(two, one, reach_episodes[1])


def resnet34(**overrides: Any) -> PolicyTrainingConfig:
    """e2e_resnet34: ResNet-34 with its BatchNorms, trained from scratch, at 32 x 24."""
    return tiny(representation={"kind": "e2e_resnet34", "image_size": (32, 24)}, **overrides)


def step_gradients(config: PolicyTrainingConfig, episodes: list[Path], group: RankGroup | None) -> dict[str, Any]:
    """The gradients of a training step's loss, taken as `fit_policy` takes it (`Fitter.over_ranks`; with `group`
    this rank's, averaged by DDP), and the BatchNorm statistics after the step's forward."""
    rng = seeded(config)
    data = load_policy_data(config, episodes[:1], [], Path("unused"), TrainingHooks())
    representation = make_representation(config, data.train.camera)
    normalization = fit_normalization(data.train, representation, rng)
    net = make_net(config, int(normalization.stats["z"][0].shape[0]))
    fitter = Fitter(config, Parts(representation, net), normalization, group=group)
    representation.train()
    net.train()
    assert config.batch_size is not None
    with fitter.over_ranks():
        fitter.loss(data.train, data.train.sample_frames(rng, config.batch_size), None, rng).backward()
    found: dict[str, Any] = {}
    for part, module in (("representation", representation), ("net", net)):
        found.update({f"grad {part}.{k}": p.grad for k, p in module.named_parameters() if p.grad is not None})
        found.update({f"{part}.{k}": b for k, b in module.named_buffers() if "running" in k})
    return found


def small_step(group: RankGroup | None) -> dict[str, torch.Tensor]:
    """A float64 step of a small net with BatchNorms and Dropout through `split_over_ranks` (this rank's half of a
    batch of 8 with `group`): its gradients and the running statistics after it."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Conv2d(3, 4, 3),
        torch.nn.BatchNorm2d(4),
        torch.nn.ReLU(),
        torch.nn.Conv2d(4, 4, 3),
        torch.nn.BatchNorm2d(4),
        torch.nn.Flatten(),
        torch.nn.Linear(64, 8),
        torch.nn.Dropout(0.3),
        torch.nn.Linear(8, 1),
    ).double()
    x, y = torch.randn(8, 3, 8, 8, dtype=torch.float64), torch.randn(8, 1, dtype=torch.float64)
    rows = group.ranks.share(8) if group is not None else range(8)
    with split_over_ranks(net, group) as model:
        ((model(x[rows.start : rows.stop]) - y[rows.start : rows.stop]) ** 2).mean().backward()
    found = {f"grad {k}": p.grad for k, p in net.named_parameters() if p.grad is not None}
    return {**found, **{k: b for k, b in net.named_buffers() if "running" in k}}


def _rank_steps(rank: int, port: int, episodes: list[Path], out: Path) -> None:
    """One of two ranks taking `small_step` and `step_gradients` (started by torch.multiprocessing); rank 0 saves
    what they found to `out`."""
    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2, timeout=timedelta(seconds=NO_HANG_S))
    try:
        group = RankGroup(Ranks(rank, 2, rank), torch.device("cpu"))
        found = {"small": small_step(group), "resnet34": step_gradients(resnet34(), episodes, group)}
        if rank == 0:
            torch.save(found, out)
    finally:
        dist.destroy_process_group()
    exit_rank(0)  # as torchrun's ranks end


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def test_batch_norms_over_two_ranks_normalise_with_the_whole_batch(reach_episodes: list[Path], tmp_path: Path) -> None:
    """Each rank forwards half the batch, its BatchNorms normalising with the whole batch's statistics (forward)
    and summing the whole batch's gradient terms (backward): the averaged gradients and the running statistics
    are those of one process with the whole batch. Exactly in float64 on a small net; to float32 rounding (which
    36 BatchNorms amplify to about 1e-5 of each gradient's largest element, as much as torch's own BatchNorm
    differs from a float64 one) on e2e_resnet34's ResNet-34, taken as `fit_policy` takes a step."""
    out = tmp_path / "rank0.pt"
    mp.spawn(_rank_steps, args=(_free_port(), reach_episodes, out), nprocs=2)
    two = torch.load(out)
    small = small_step(None)
    assert sorted(two["small"]) == sorted(small)
    for key in small:
        torch.testing.assert_close(two["small"][key], small[key], rtol=1e-12, atol=1e-12, msg=key)
    one = step_gradients(resnet34(), reach_episodes, None)
    assert sorted(two["resnet34"]) == sorted(one) and sum("running_mean" in k for k in one) == 36
    for key in one:
        if key == "grad representation.net.head.bias":  # before the channels' spatial softmax: see assert_same_policy
            continue
        scale = float(one[key].abs().max())
        assert scale > 0, key
        assert float((two["resnet34"][key] - one[key]).abs().max()) <= 1e-4 * scale, key


def test_resnet34_trains_over_two_ranks_as_in_one_process(reach_episodes: list[Path], tmp_path: Path) -> None:
    """A whole e2e_resnet34 run on two ranks: the step's loss and the BatchNorm statistics are one process's (the
    optimizer's sign-like first step leaves the held-out loss to float rounding's amplification)."""
    config = resnet34(steps=1, eval_every=1)
    two = on_two_ranks(config, reach_episodes, tmp_path / "two")
    one = in_one_process(config, reach_episodes, tmp_path / "one")
    assert sorted(two.metrics) == [0]
    assert two.metrics[0]["loss"] == pytest.approx(one.metrics[0]["loss"], rel=1e-5)
    assert two.metrics[0]["held_out_loss"] == pytest.approx(one.metrics[0]["held_out_loss"], rel=1e-4)
    a = load_policy_model(Path(two.summary["model_path"])).representation.state_dict()
    b = load_policy_model(Path(one.summary["model_path"])).representation.state_dict()
    norms = [k for k in b if "running" in k or "num_batches_tracked" in k]
    assert len(norms) == 3 * 36 and int(a["net.stem.1.num_batches_tracked"]) == 1
    for key in norms:
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-6, msg=key)


def test_a_killed_rank_fails_the_run_naming_it_without_a_hang(reach_episodes: list[Path], tmp_path: Path) -> None:
    outcome: dict[str, str] = {}
    pids: dict[int, int] = {}

    def log(line: str) -> None:
        pids.update({int(r): int(p) for r, p in re.findall(r"rank (\d+) on [^,]*, pid (\d+)", line)})

    def kill_rank_1(step: int, metrics: dict[str, float]) -> None:
        if step == 2:
            os.kill(pids[1], signal.SIGKILL)

    def train() -> None:
        try:
            train_policy_on_ranks(
                tiny(steps=100_000, nproc_per_node=2),
                reach_episodes[:1],
                [],
                tmp_path / "out",
                tmp_path,
                tmp_path / "ranks",
                device_type="cpu",
                hooks=TrainingHooks(on_metrics=kill_rank_1, log=log),
            )
        except RankFailedError as error:
            outcome["error"] = str(error)

    thread = threading.Thread(target=train, daemon=True)
    thread.start()
    thread.join(NO_HANG_S * 3)  # the ranks start, take 2 steps, then one dies
    assert not thread.is_alive(), "the run hangs after its rank 1 was killed"
    assert outcome["error"].startswith("rank 1 died from signal SIGKILL (local rank 1 on "), outcome
    assert f"pid {pids[1]}" in outcome["error"] and "rank 0 was stopped (SIGTERM)" in outcome["error"]


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"representation": "gt_2d"}, r"gt_2d trains in one process: .* \(ae, e2e, e2e_resnet34\) train over several"),
        ({"representation": "dd_2d"}, r"dd_2d trains in one process"),
        ({"representation": "e2e", "batch_size": 3}, "batch_size 3 is not divisible by the world size 2"),
        ({"representation": "e2e", "policy": "lstm", "batch_size": 5}, "batch_size / world size of a step's windows"),
        ({"representation": "ae", "batch_size": 6, "nproc_per_node": 3}, "batches of 16 images"),
        ({"representation": "e2e", "nnodes": 2}, "nnodes 2 needs master_addr"),
    ],
)
def test_a_world_size_the_run_cannot_take_is_refused(config: dict[str, Any], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        PolicyTrainingConfig.model_validate({"nproc_per_node": 2, **config})


def test_the_stored_config_says_how_many_processes_trained_it() -> None:
    config = PolicyTrainingConfig(representation="e2e", nproc_per_node=2, nnodes=2, master_addr="10.0.0.5")
    stored = config.model_dump(mode="json")
    assert (stored["nproc_per_node"], stored["nnodes"], stored["batch_size"]) == (2, 2, 16)
    assert PolicyTrainingConfig.model_validate(stored).world_size == 4
    assert PolicyTrainingConfig().world_size == 1
