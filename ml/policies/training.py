"""Train a behaviour-cloning policy on demonstrations: load, (pre)compute the representation, fit, checkpoint, save.

Independent of the job queue: callers pass hooks for metrics, checkpoints and stopping (`TrainingHooks`). Every
network of the run (the descriptor network computing the cached descriptor images, the autoencoder, the
representation, the policy) is on one device (`ml.device`); the data stays on the CPU and batches are copied there.

`train_policy` runs in this process. Over several processes (`ml.policies.distributed`) the starter loads the data
(`load_policy_data`) once for every rank, each rank fits (`fit_policy` with its group: its share of every batch,
of the autoencoder's pre-training too) and rank 0 saves (`save_trained_policy`); a checkpoint holds nothing of the
world size, so a run resumes from one with any number of processes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ml.descriptors.model import load_descriptor_model
from ml.descriptors.network import DenseDescriptorNet
from ml.device import prepare_module, resolve
from ml.distributed import RankGroup, broadcast_object, rank_mean
from ml.policies.builders import make_net, make_representation
from ml.policies.config import PolicyTrainingConfig
from ml.policies.data import PolicyDataset
from ml.policies.descriptor_sets import choose_descriptor_sets
from ml.policies.fitting import Fitter, Parts, fit_normalization
from ml.policies.loading import load_dataset, write_int8
from ml.policies.representation_configs import AE_PRETRAIN_BATCH, Autoencoder
from ml.policies.runtime import Normalization, PolicyModel, file_sha256, save_policy
from ml.training_loop import Optimization, TrainingHooks, run_steps
from sim.episode_reader import EpisodeReader

LOG_EVERY = 25
INT8_FILE = "descriptor_int8.onnx"  # beside policy.pt


@dataclass
class _Descriptors:
    """The descriptor network of a dd_2d / dd_3d run (all None for the other representations)."""

    net: DenseDescriptorNet | None = None
    frozen: DenseDescriptorNet | None = None  # the same network when it is not trained with the policy
    sha: str | None = None
    image_size: tuple[int, int] | None = None
    path: Path | None = None


@dataclass
class _Fitted:
    """How the optimization went."""

    start: int
    losses: list[float] = field(default_factory=list)
    held_out_loss: float | None = None
    seconds: float = 0.0


@dataclass
class PolicyData:
    """The loaded training and held-out frames, and the int8 descriptor copy written from them."""

    train: PolicyDataset
    held_out: PolicyDataset | None
    control_rate_hz: float
    int8: Any = None


@dataclass
class _Built:
    """The representation and the policy network, and what they were built from."""

    representation: nn.Module
    net: nn.Module
    normalization: Normalization
    descriptor_set: np.ndarray | None
    second_set: np.ndarray | None
    tracking: Any
    encoder: Any


@dataclass
class TrainedPolicy:
    """A fitted run: its modules and how the optimization went."""

    built: _Built
    fitted: _Fitted
    descriptors: _Descriptors


def seeded(cfg: PolicyTrainingConfig) -> np.random.Generator:
    """Seed the run's random streams: torch's global one (network weights, dropout) and, returned, the numpy one
    (batches, noise)."""
    torch.manual_seed(cfg.seed)
    return np.random.default_rng(cfg.seed)


def train_policy(
    config: PolicyTrainingConfig,
    train_paths: list[Path],
    eval_paths: list[Path],
    out_dir: Path,
    resume: dict[str, Any] | None = None,
    hooks: TrainingHooks | None = None,
    descriptor_model_path: Path | None = None,
    descriptor_set: np.ndarray | None = None,
    cache_dir: Path | None = None,
    device: str | torch.device | None = None,
) -> dict[str, Any]:
    """Train the policy `config` describes in this process; writes `out_dir/policy.pt` (and, with a frozen
    descriptor network, its int8 copy `out_dir/descriptor_int8.onnx`) and returns a summary.

    Args:
        descriptor_model_path: the descriptor model (dd_2d, dd_3d).
        descriptor_set: (P, D) descriptors picked by the user (default: sampled from a reference frame).
        cache_dir: where coarse descriptor images are kept between runs.
        device: where the networks train (default: the config's `device`, auto when it names none).
    """
    hooks = hooks or TrainingHooks()
    cfg = config.resolve()
    if not train_paths:
        raise ValueError("no training episodes")
    run_on = resolve(device if device is not None else cfg.device)
    rng = seeded(cfg)
    descriptors = _descriptor_model(cfg, descriptor_model_path, run_on)
    data = load_policy_data(cfg, train_paths, eval_paths, out_dir, hooks, descriptors, cache_dir)
    trained = fit_policy(cfg, data, rng, resume, hooks, run_on, descriptors=descriptors, descriptor_set=descriptor_set)
    return save_trained_policy(cfg, trained, data, train_paths, out_dir)


def fit_policy(
    cfg: PolicyTrainingConfig,
    data: PolicyData,
    rng: np.random.Generator,
    resume: dict[str, Any] | None,
    hooks: TrainingHooks,
    device: torch.device,
    group: RankGroup | None = None,
    descriptors: _Descriptors | None = None,
    descriptor_set: np.ndarray | None = None,
) -> TrainedPolicy:
    """Build the representation and the network on `device` and fit them, from `resume` when given; alone, or as
    one rank of `group` taking its share of every batch (`rng` and torch's stream `seeded` alike on every rank)."""
    assert cfg.steps
    descriptors = descriptors or _Descriptors()
    rep = cfg.representation
    pretrain_steps = rep.ae_pretrain_steps if isinstance(rep, Autoencoder) else 0  # counted in the progress
    built = _build(cfg, data, descriptors, descriptor_set, resume, hooks, rng, pretrain_steps, device, group)

    def extra() -> dict[str, Any]:
        return {
            "normalization": built.normalization.to_json(),
            "descriptor_set": None if built.descriptor_set is None else built.descriptor_set.tolist(),
            "second_descriptor_set": None if built.second_set is None else built.second_set.tolist(),
            "encoder": None if built.encoder is None else built.encoder.state_dict(),
        }

    parts = Parts(built.representation, built.net)
    fitted = _fit(cfg, parts, built.normalization, data, rng, resume, hooks, extra, pretrain_steps, group)
    return TrainedPolicy(built, fitted, descriptors)


def save_trained_policy(
    cfg: PolicyTrainingConfig, trained: TrainedPolicy, data: PolicyData, train_paths: list[Path], out_dir: Path
) -> dict[str, Any]:
    """Write the fitted policy as `out_dir/policy.pt`; the run's summary."""
    assert cfg.steps
    built, fitted, descriptors = trained.built, trained.fitted, trained.descriptors
    train, held_out = data.train, data.held_out
    model = PolicyModel(
        config=cfg,
        representation=built.representation,
        net=built.net,
        normalization=built.normalization,
        camera=train.camera,
        object_name=_object_of(train_paths[0]),
        control_rate_hz=data.control_rate_hz,
        descriptor_net=descriptors.frozen,
        descriptor_model_path=descriptors.path,
        second_camera=train.second_camera,
        int8_descriptor=data.int8,
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    path = save_policy(model, out_dir / "policy.pt")
    return {
        "model_path": str(path),
        "method": cfg.method,
        "steps": cfg.steps,
        "train_frames": len(train),
        "held_out_frames": 0 if held_out is None else len(held_out),
        "final_loss": float(np.mean(fitted.losses[-LOG_EVERY:])) if fitted.losses else None,
        "held_out_loss": fitted.held_out_loss,
        "steps_per_second": (cfg.steps - fitted.start) / fitted.seconds if fitted.seconds > 0 else None,
        "descriptor_set": None if built.descriptor_set is None else built.descriptor_set.tolist(),
        "keypoint_tracking": built.tracking,
    }


def load_policy_data(
    cfg: PolicyTrainingConfig,
    train_paths: list[Path],
    eval_paths: list[Path],
    out_dir: Path,
    hooks: TrainingHooks,
    descriptors: _Descriptors | None = None,
    cache_dir: Path | None = None,
) -> PolicyData:
    """The frames (at the LSTM's rate for an LSTM); with a frozen descriptor network (`descriptors`, dd_2d and
    dd_3d), its cached descriptor images in place of the images and its int8 copy beside them."""
    descriptors = descriptors or _Descriptors()
    control_rate = float(EpisodeReader(train_paths[0]).attrs.get("control_rate_hz", 10.0))
    stride = max(1, round(control_rate / cfg.lstm_rate_hz)) if cfg.policy == "lstm" else 1
    t_load = time.perf_counter()
    # Descriptor networks see the images at the size they were trained on; the other encoders at their image_size.
    dd = cfg.descriptor_keypoints
    image_size = descriptors.image_size if dd is not None else cfg.representation.resize_images_to
    load = (cfg, stride, descriptors.frozen, descriptors.sha, cache_dir, image_size)
    train = load_dataset(train_paths, *load)
    held_out = load_dataset(eval_paths, *load) if eval_paths else None
    hooks.log(f"loaded {len(train)} frames of {len(train_paths)} episodes in {time.perf_counter() - t_load:.1f}s")
    data = PolicyData(train, held_out, control_rate)
    if descriptors.frozen is not None and dd is not None and dd.int8_copy:
        out_dir.mkdir(parents=True, exist_ok=True)
        data.int8 = write_int8(descriptors.frozen, train, out_dir / INT8_FILE)
        hooks.log(f"int8 descriptor network written ({len(train.episodes)} episodes' frames calibrate it)")
    return data


def _build(
    cfg: PolicyTrainingConfig,
    data: PolicyData,
    descriptors: _Descriptors,
    descriptor_set: np.ndarray | None,
    resume: dict[str, Any] | None,
    hooks: TrainingHooks,
    rng: np.random.Generator,
    pretrain_steps: int,
    device: torch.device,
    group: RankGroup | None = None,
) -> _Built:
    """The descriptor sets, the (pre-trained) encoder, the representation, its normalization and the network, on
    `device`; z is computed once per frame when nothing of the representation trains. Over the ranks of `group`
    the autoencoder pre-trains data-parallel and every rank takes rank 0's normalization."""
    assert cfg.steps
    train, held_out = data.train, data.held_out
    d_set, second_set, tracking = choose_descriptor_sets(
        cfg, train, held_out, descriptors.net, descriptor_set, resume, hooks
    )
    encoder = None
    if isinstance(cfg.representation, Autoencoder):
        total_steps = pretrain_steps + cfg.steps
        encoder = _pretrain_autoencoder(cfg.representation, cfg.seed, train, resume, hooks, total_steps, device, group)
    representation = make_representation(
        cfg, train.camera, descriptors.net, d_set, encoder, train.second_camera, second_set
    )
    representation = prepare_module(representation, device)
    if resume is not None:
        representation.load_state_dict(resume["representation"])
        normalization = Normalization.from_json(resume["normalization"], Path("checkpoint"))
    else:
        # Every rank draws its sample.
        normalization = fit_normalization(train, representation, rng, device, cfg.representation.z_one_scale)
        if group is not None and group.ranks.world_size > 1:
            normalization = broadcast_object(normalization)  # rank 0's weights: the ones DDP gives every rank
    net = prepare_module(make_net(cfg, int(normalization.stats["z"][0].shape[0])), device)
    if not any(p.requires_grad for p in representation.parameters()):
        representation.eval()
        for dataset in (train, held_out):
            if dataset is not None:
                dataset.precompute_z(representation, device=device)
        hooks.log("the representation has nothing to train: z computed once per frame")
    return _Built(representation, net, normalization, d_set, second_set, tracking, encoder)


def _descriptor_model(cfg: PolicyTrainingConfig, path: Path | None, device: torch.device) -> _Descriptors:
    rep = cfg.representation
    if not rep.needs_descriptors:
        return _Descriptors()
    if path is None:
        raise ValueError(f"{rep.kind} needs a descriptor model")
    model = load_descriptor_model(path, device)
    frozen = model.net.requires_grad_(False) if rep.frozen_descriptors else None
    return _Descriptors(model.net, frozen, file_sha256(path), model.image_size, path)


def _fit(
    cfg: PolicyTrainingConfig,
    parts: Parts,
    normalization: Normalization,
    data: PolicyData,
    rng: np.random.Generator,
    resume: dict[str, Any] | None,
    hooks: TrainingHooks,
    extra: Any,
    pretrain_steps: int,
    group: RankGroup | None = None,
) -> _Fitted:
    """RMSProp over the policy (and whatever of the representation trains), from `resume` when given; over the
    ranks of `group`, each forwarding its share of every batch (and of the held-out frames)."""
    assert cfg.steps and cfg.lr and cfg.lr_decay and cfg.lr_decay_every and cfg.batch_size
    net, representation = parts.net, parts.representation
    params: list[nn.Parameter] = list(net.parameters()) + [p for p in representation.parameters() if p.requires_grad]
    optimizer = torch.optim.RMSprop(params, lr=cfg.lr, alpha=0.9)
    schedule = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_decay_every, gamma=cfg.lr_decay)
    optimization = Optimization({"net": net, "representation": representation}, optimizer, schedule, rng, extra=extra)
    fitted = _Fitted(start=optimization.restore(resume))
    if resume is not None:
        hooks.log(f"resumed policy training at step {fitted.start}")
    fitter = Fitter(cfg, parts, normalization, group=group)  # on the policy network's device
    representation.train()
    net.train()
    steps, batch = cfg.steps, cfg.batch_size
    train, held_out = data.train, data.held_out

    def step(i: int) -> dict[str, float]:
        if fitter.lstm:
            idx, valid = train.sample_windows(rng, batch, cfg.sequence_length)
            loss = fitter.loss(train, idx, valid, rng)
        else:
            loss = fitter.loss(train, train.sample_frames(rng, batch), None, rng)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        optimizer.step()
        schedule.step()
        fitted.losses.append(rank_mean(float(loss.detach()), group))  # the batch's loss
        last = i + 1 == steps
        metrics: dict[str, float] = {"progress": (pretrain_steps + i + 1) / (pretrain_steps + steps)}
        if (i + 1) % LOG_EVERY == 0 or last:
            metrics["loss"] = float(np.mean(fitted.losses[-LOG_EVERY:]))
            metrics["lr"] = float(schedule.get_last_lr()[0])
        if held_out is not None and ((i + 1) % cfg.eval_every == 0 or last):
            fitted.held_out_loss = fitter.held_out_loss(held_out)
            metrics["held_out_loss"] = fitted.held_out_loss
        return metrics

    started = time.perf_counter()
    with fitter.over_ranks():
        run_steps(optimization, fitted.start, steps, step, hooks, cfg.checkpoint_every)
    fitted.seconds = time.perf_counter() - started
    representation.eval()
    net.eval()
    return fitted


def _object_of(path: Path) -> str:
    from sim.tasks import paper_tasks

    task = str(EpisodeReader(path).attrs["task"])
    return paper_tasks()[task][0].object


def _pretrain_autoencoder(
    rep: Autoencoder,
    seed: int,
    train: PolicyDataset,
    resume: dict[str, Any] | None,
    hooks: TrainingHooks,
    total_steps: int,
    device: torch.device,
    group: RankGroup | None = None,
) -> Any:
    """The AE baseline's encoder: pre-trained on `device` on the training images (masked reconstruction when
    asked), over the ranks of `group` when given; `total_steps` (pre-training and policy) is what its progress
    counts against."""
    from ml.policies.spatial_softmax import SpatialSoftmaxEncoder, pretrain_autoencoder

    if resume is not None and resume.get("encoder") is not None:
        encoder = SpatialSoftmaxEncoder(feature_points=rep.keypoints)
        encoder.load_state_dict(resume["encoder"])
        return encoder
    images = np.concatenate([e.rgb for e in train.episodes if e.rgb is not None])
    masks = np.concatenate([e.mask for e in train.episodes if e.mask is not None]) if rep.ae_masked else None
    hooks.log(f"pre-training the autoencoder on {len(images)} images for {rep.ae_pretrain_steps} steps")

    def on_step(step: int, loss: float) -> None:
        if (step + 1) % LOG_EVERY == 0:
            hooks.on_metrics(step, {"ae_loss": loss, "progress": (step + 1) / total_steps})

    auto = pretrain_autoencoder(
        images,
        masks,
        rep.ae_pretrain_steps,
        batch_size=AE_PRETRAIN_BATCH,
        seed=seed,
        feature_points=rep.keypoints,
        on_step=on_step,
        device=device,
        group=group,
    )
    return auto.encoder
