"""Train dense descriptors on demonstrations (pixelwise contrastive loss), checkpoint, resume, evaluate.

The function is independent of the job queue: callers pass callbacks for metrics, checkpoints and stopping. The
network trains on one device (`ml.device`): pairs are sampled on the CPU and copied there, the forward pass runs
under that device's autocast, the loss in float32.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ml.correspondence.loss import ContrastiveLossConfig, LossTerms, NonMatches, PixelPairs, pixelwise_contrastive_loss
from ml.correspondence.pairs import CorrespondencePairs, TrainingPair
from ml.descriptors.config import DescriptorTrainingConfig
from ml.descriptors.model import DescriptorModel, save_descriptor_model
from ml.descriptors.network import DenseDescriptorNet
from ml.descriptors.quality import cdf_plot_png, cross_episode_case, cross_view_case
from ml.device import autocast, module_device, prepare_module, resolve, to_device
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


def training_step(
    net: DenseDescriptorNet, optimizer: torch.optim.Optimizer, pair: TrainingPair, loss_config: ContrastiveLossConfig
) -> LossTerms:
    """One optimization step on one image pair, on the network's device: forward both images (under the device's
    autocast), contrastive loss in float32, backward, update."""
    device = module_device(net)
    pair = pair_on(pair, device)
    with autocast(device):
        des = net(torch.stack([pair.image_a, pair.image_b]))
    des = des.float()
    terms = pixelwise_contrastive_loss(
        des[0], des[1], PixelPairs(pair.uv_a, pair.uv_b), pair.non_match_masked, pair.non_match_background, loss_config
    )
    optimizer.zero_grad(set_to_none=True)
    terms.total.backward()
    optimizer.step()
    return terms


def train_descriptors(
    config: DescriptorTrainingConfig,
    train_paths: list[Path],
    eval_paths: list[Path],
    out_dir: Path,
    resume: dict[str, Any] | None = None,
    hooks: TrainingHooks | None = None,
    device: str | torch.device | None = None,
) -> dict[str, Any]:
    """Train on `device` (default: the config's, auto when it names none), save the model to
    `out_dir/descriptor_model.pt`, evaluate; returns the summary."""
    hooks = hooks or TrainingHooks()
    cfg = config.resolve()
    assert cfg.steps is not None and cfg.matches_per_pair is not None and cfg.lr_decay_every is not None
    net = prepare_module(_make_net(cfg), resolve(device if device is not None else cfg.device))
    net.train()
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    schedule = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_decay_every, gamma=cfg.lr_decay)
    rng = np.random.default_rng(cfg.seed)
    generator = torch.Generator().manual_seed(cfg.seed)
    optimization = Optimization({"net": net}, optimizer, schedule, rng, generator)
    start = optimization.restore(resume)
    if resume is not None:
        hooks.log(f"resumed descriptor training at step {start}")
    loss_config = ContrastiveLossConfig(margin_masked=cfg.margin, margin_background=cfg.margin)
    t_load = time.perf_counter()
    pairs = make_pairs(cfg, train_paths)
    hooks.log(
        f"loaded {pairs.frame_count} frames of {len(train_paths)} episodes in {time.perf_counter() - t_load:.1f}s"
    )

    def step(i: int) -> dict[str, float]:
        pair = None
        while pair is None:
            pair = pairs.sample(rng, generator)
        terms = training_step(net, optimizer, pair, loss_config)
        schedule.step()
        return {**terms.logs(), "lr": float(schedule.get_last_lr()[0]), "progress": (i + 1) / cfg.steps}

    run_steps(optimization, start, cfg.steps, step, hooks, cfg.checkpoint_every)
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
        "train_episodes": len(train_paths),
        "held_out_episodes": len(eval_paths),
        "initialized_from": net.initialized_from,
        "quality": quality,
    }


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
