"""Train dense descriptors on demonstrations (pixelwise contrastive loss), checkpoint, resume, evaluate.

The functions are independent of the job queue: callers pass callbacks for metrics, checkpoints and stopping. A
step takes `batch_size` image pairs, each drawn from streams of its own (`pair_streams`), and minimizes the mean of
their losses. The network trains on one device (`ml.device`): pairs are sampled on the CPU and copied there, the
forward pass runs under that device's autocast, the loss in float32. Run as one rank of several
(`ml.descriptors.distributed`), it takes its share of each batch and DDP averages the gradients.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ml.correspondence.loss import ContrastiveLossConfig, LossTerms, NonMatches, PixelPairs, pixelwise_contrastive_loss
from ml.correspondence.pairs import CorrespondencePairs, TrainingPair
from ml.descriptors.config import DescriptorTrainingConfig
from ml.descriptors.model import DescriptorModel, save_descriptor_model
from ml.descriptors.network import DenseDescriptorNet
from ml.descriptors.quality import cdf_plot_png, cross_episode_case, cross_view_case
from ml.device import autocast, module_device, prepare_module, resolve, to_device
from ml.distributed import BatchNormStatistics, RankGroup, accumulating, batch_mean, data_parallel
from ml.frames import FrameImages, load_frame, open_episode
from ml.training_loop import Optimization, TrainingHooks, run_steps


def _make_net(config: DescriptorTrainingConfig) -> DenseDescriptorNet:
    torch.manual_seed(config.seed)
    return DenseDescriptorNet(config.network())


def make_pairs(config: DescriptorTrainingConfig, paths: list[Path]) -> CorrespondencePairs:
    """The training-pair sampler a resolved config asks for."""
    assert config.matches_per_pair is not None
    return CorrespondencePairs(
        paths,
        config.size,
        matches_per_pair=config.matches_per_pair,
        non_matches_per_match=config.non_matches_per_match,
        fraction_on_mask=config.non_match_fraction_on_mask,
        augment=config.augment,
        photometric_max_diff=config.photometric_max_diff,
        static_scene_pairs=config.static_scene_pairs,
        crop_size=config.crop_size,
    )


def pair_on(pair: TrainingPair, device: torch.device) -> TrainingPair:
    """A training pair's tensors on `device` (the pair itself on the CPU)."""
    if device.type == "cpu":
        return pair

    def move(non_matches: NonMatches) -> NonMatches:
        return NonMatches(*(to_device(t, device) for t in non_matches))

    return TrainingPair(
        to_device(pair.image_a, device),
        to_device(pair.image_b, device),
        to_device(pair.uv_a, device),
        to_device(pair.uv_b, device),
        move(pair.non_match_masked),
        move(pair.non_match_background),
    )


def pair_streams(seed: int, step: int, index: int) -> tuple[np.random.Generator, torch.Generator]:
    """The random streams the `index`-th pair of step `step` is drawn from: made from the run's seed and the
    pair's place alone, so whichever rank draws it (or one process drawing the whole batch) gets the same pair,
    and a run resumed at a step draws what it would have drawn."""
    rng = np.random.default_rng([seed, step, index, 0])
    torch_seed = int(np.random.SeedSequence([seed, step, index, 1]).generate_state(1, np.uint64)[0])
    return rng, torch.Generator().manual_seed(torch_seed)


def draw_pair(pairs: CorrespondencePairs, seed: int, step: int, index: int) -> TrainingPair:
    """The `index`-th training pair of step `step` (draws again from its streams where a draw finds no matches)."""
    rng, generator = pair_streams(seed, step, index)
    pair = None
    while pair is None:
        pair = pairs.sample(rng, generator)
    return pair


def pair_loss(model: nn.Module, pair: TrainingPair, loss_config: ContrastiveLossConfig) -> LossTerms:
    """The contrastive loss of one image pair on the network's device: both images forwarded together (under the
    device's autocast; a DDP-wrapped network too), the loss in float32."""
    device = module_device(model)
    pair = pair_on(pair, device)
    with autocast(device):
        des = model(torch.stack([pair.image_a, pair.image_b]))
    des = des.float()
    return pixelwise_contrastive_loss(
        des[0], des[1], PixelPairs(pair.uv_a, pair.uv_b), pair.non_match_masked, pair.non_match_background, loss_config
    )


def training_step(
    net: DenseDescriptorNet, optimizer: torch.optim.Optimizer, pair: TrainingPair, loss_config: ContrastiveLossConfig
) -> LossTerms:
    """One optimization step on one image pair: `pair_loss`, backward, update."""
    terms = pair_loss(net, pair, loss_config)
    optimizer.zero_grad(set_to_none=True)
    terms.total.backward()
    optimizer.step()
    return terms


def batch_step(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    pairs: Sequence[TrainingPair],
    loss_config: ContrastiveLossConfig,
) -> list[dict[str, float]]:
    """One optimization step on this rank's pairs of a batch; the logs of each pair.

    Each pair is forwarded on its own (its BatchNorm statistics are its two images', however the batch is split)
    and backpropagated with its loss over the number of pairs, so the gradient is that of the mean loss; under DDP
    the last backward averages it over the ranks, which makes it the mean over the global batch.
    """
    optimizer.zero_grad(set_to_none=True)
    logs = []
    for n, pair in enumerate(pairs):
        with accumulating(model, last=n == len(pairs) - 1):
            terms = pair_loss(model, pair, loss_config)
            (terms.total / len(pairs)).backward()
        logs.append(terms.logs())
    optimizer.step()
    return logs


def check_resume(resume: dict[str, Any] | None, config: DescriptorTrainingConfig) -> None:
    """A checkpoint continues only the run with its global batch (checkpoints before batches had one pair)."""
    if resume is not None and int(resume.get("batch_size", 1)) != config.batch_size:
        raise ValueError(
            f"the checkpoint at step {resume['step']} was trained with batch_size {resume.get('batch_size', 1)}; "
            f"this run asks for {config.batch_size}: resume with the same global batch (any world size)"
        )


def fit_descriptor_net(
    config: DescriptorTrainingConfig,
    train_paths: list[Path],
    resume: dict[str, Any] | None = None,
    hooks: TrainingHooks | None = None,
    device: str | torch.device | None = None,
    group: RankGroup | None = None,
) -> tuple[DenseDescriptorNet, CorrespondencePairs]:
    """Optimize a descriptor network on pairs of `train_paths`; the trained network and the pair sampler.

    Alone on `device` (default: the config's, auto when it names none), or as one rank of `group` (on its device),
    taking its share of every step's batch. The checkpoints hold the step and the global batch, nothing of the
    world size: a run resumes from one with any number of processes.
    """
    hooks = hooks or TrainingHooks()
    cfg = config.resolve()
    assert cfg.steps is not None and cfg.lr_decay_every is not None
    check_resume(resume, cfg)
    on = group.device if group is not None else resolve(device if device is not None else cfg.device)
    net = prepare_module(_make_net(cfg), on)
    net.train()
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    schedule = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_decay_every, gamma=cfg.lr_decay)
    # The pairs draw from their own streams (`pair_streams`); these two stay in the checkpoint's format.
    rng, generator = np.random.default_rng(cfg.seed), torch.Generator().manual_seed(cfg.seed)
    extra = {"batch_size": cfg.batch_size}
    optimization = Optimization({"net": net}, optimizer, schedule, rng, generator, extra=lambda: dict(extra))
    start = optimization.restore(resume)
    if resume is not None:
        hooks.log(f"resumed descriptor training at step {start}")
    loss_config = ContrastiveLossConfig(margin_masked=cfg.margin, margin_background=cfg.margin)
    t_load = time.perf_counter()
    pairs = make_pairs(cfg, train_paths)
    hooks.log(
        f"loaded {pairs.frame_count} frames of {len(train_paths)} episodes in {time.perf_counter() - t_load:.1f}s"
    )
    share = group.ranks.share(cfg.batch_size) if group is not None else range(cfg.batch_size)
    model, statistics = net, None
    if group is not None and group.ranks.world_size > 1:
        model, statistics = data_parallel(net, group), BatchNormStatistics(net, group, len(share))

    def step(i: int) -> dict[str, float]:
        batch = [draw_pair(pairs, cfg.seed, i, j) for j in share]
        if statistics is not None:
            statistics.before_step()
        logs = batch_step(model, optimizer, batch, loss_config)
        if statistics is not None:
            statistics.after_step()
        schedule.step()
        mean = batch_mean(logs, cfg.batch_size, group)
        return {**mean, "lr": float(schedule.get_last_lr()[0]), "progress": (i + 1) / cfg.steps}

    run_steps(optimization, start, cfg.steps, step, hooks, cfg.checkpoint_every)
    return net, pairs


def finish_descriptor_training(
    net: DenseDescriptorNet,
    pairs: CorrespondencePairs,
    config: DescriptorTrainingConfig,
    eval_paths: list[Path],
    out_dir: Path,
    train_episodes: int,
) -> dict[str, Any]:
    """Save the trained network as `out_dir/descriptor_model.pt` and evaluate it on `eval_paths`; the summary."""
    cfg = config.resolve()
    net.eval()
    model = DescriptorModel(net=net, config=cfg, stats=_descriptor_stats(net, pairs))
    out_dir.mkdir(parents=True, exist_ok=True)
    model_path = save_descriptor_model(model, out_dir / "descriptor_model.pt")
    quality = evaluate_quality(model, eval_paths, cfg) if eval_paths else {}
    plot_path = None
    if quality:
        plot_path = out_dir / "correspondence_quality.png"
        from sim.atomic_io import atomic_write_bytes

        atomic_write_bytes(plot_path, quality.pop("_plot_png"))
    return {
        "steps": cfg.steps,
        "model_path": str(model_path),
        "plot_path": str(plot_path) if plot_path else None,
        "train_episodes": train_episodes,
        "held_out_episodes": len(eval_paths),
        "initialized_from": net.initialized_from,
        "quality": quality,
    }


def train_descriptors(
    config: DescriptorTrainingConfig,
    train_paths: list[Path],
    eval_paths: list[Path],
    out_dir: Path,
    resume: dict[str, Any] | None = None,
    hooks: TrainingHooks | None = None,
    device: str | torch.device | None = None,
) -> dict[str, Any]:
    """Train in this process on `device` (default: the config's, auto when it names none), save the model to
    `out_dir/descriptor_model.pt`, evaluate; returns the summary. (Several processes:
    `ml.descriptors.distributed.train_descriptors_on_ranks`.)"""
    net, pairs = fit_descriptor_net(config, train_paths, resume, hooks, device)
    return finish_descriptor_training(net, pairs, config, eval_paths, out_dir, len(train_paths))


@torch.no_grad()
def _descriptor_stats(net: DenseDescriptorNet, pairs: CorrespondencePairs, frames: int = 8) -> dict[str, list[float]]:
    """Per-channel mean and std of descriptors on the object masks of a few training frames."""
    values = []
    device = module_device(net)
    for episode in pairs.views[:frames]:
        view = episode[len(episode) // 2][pairs.cameras[0]]
        des = net(view.frame.rgb_tensor()[None].to(device))[0].cpu()
        mask = torch.from_numpy(view.mask)
        if mask.any():
            values.append(des[:, mask].T)
    if not values:
        return {"mean": [], "std": []}
    allv = torch.cat(values)
    return {"mean": allv.mean(0).tolist(), "std": allv.std(0).tolist()}


def _describer(net: DenseDescriptorNet) -> Callable[[FrameImages], torch.Tensor]:
    """Descriptor images of frames (on the CPU), computed once each on the network's device."""
    cache: dict[tuple[str, int, str], torch.Tensor] = {}
    device = module_device(net)

    @torch.no_grad()
    def describe(frame: FrameImages) -> torch.Tensor:
        key = (frame.episode, frame.index, frame.camera)
        if key not in cache:
            cache[key] = net(frame.rgb_tensor()[None].to(device))[0].cpu()
        return cache[key]

    return describe


def evaluate_quality(
    model: DescriptorModel, eval_paths: list[Path], config: DescriptorTrainingConfig
) -> dict[str, Any]:
    """Quality of `model` and of the same network untrained, on held-out episodes (ground truth from the sim)."""
    rng = np.random.default_rng(config.seed + 1)
    readers = [open_episode(p) for p in eval_paths]
    cameras = sorted(readers[0].camera_names())
    size = config.size
    frames: dict[tuple[int, int, str], FrameImages] = {}

    def frame(e: int, t: int, c: str) -> FrameImages:
        if (e, t, c) not in frames:
            frames[(e, t, c)] = load_frame(readers[e], t, c, size, ground_truth=True)
        return frames[(e, t, c)]

    view_pairs, episode_pairs = [], []
    for _ in range(config.eval_pairs):
        e = int(rng.integers(len(readers)))
        t = int(rng.integers(len(readers[e])))
        view_pairs.append((frame(e, t, cameras[0]), frame(e, t, cameras[1])))
        if len(readers) >= 2:
            e1, e2 = rng.choice(len(readers), 2, replace=False)
            c = cameras[int(rng.integers(len(cameras)))]
            episode_pairs.append(
                (
                    frame(int(e1), int(rng.integers(len(readers[e1]))), c),
                    frame(int(e2), int(rng.integers(len(readers[e2]))), c),
                )
            )
    untrained = prepare_module(_make_net(config), module_device(model.net)).eval()
    results: dict[str, Any] = {}
    curves = {}
    for label, net in (("trained", model.net), ("untrained", untrained)):
        describe = _describer(net)
        a = cross_view_case(view_pairs, describe, config.eval_pixels_per_pair, np.random.default_rng(config.seed + 2))
        b = cross_episode_case(
            episode_pairs, describe, config.eval_pixels_per_pair, np.random.default_rng(config.seed + 3)
        )
        results[label] = {"cross_view": a.summary(), "cross_episode": b.summary()}
        curves[f"{label}: other camera"] = results[label]["cross_view"]
        curves[f"{label}: other episode"] = results[label]["cross_episode"]
    results["_plot_png"] = cdf_plot_png(curves, "best-match error on held-out episodes")
    return results
