"""Train a behaviour-cloning policy on demonstrations: load, (pre)compute the representation, fit, checkpoint, save.

Independent of the job queue: callers pass hooks for metrics, checkpoints and stopping (`TrainingHooks`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ml.correspondence.robot_cells import episode_robot_cells
from ml.descriptors.cache import cached_descriptors, episode_descriptors
from ml.descriptors.descriptor_set import erode_keeping, farthest_point_pixels
from ml.descriptors.int8 import calibration_frames, write_int8_net
from ml.descriptors.model import load_descriptor_model
from ml.descriptors.network import DenseDescriptorNet
from ml.descriptors.training import TrainingHooks
from ml.policies.builders import make_net, make_representation
from ml.policies.config import PolicyTrainingConfig
from ml.policies.data import DEPTH, GT_2D, GT_3D, MASK, RGB, PolicyDataset, PolicyEpisode, Z, load_policy_episode
from ml.policies.keypoint_tracking import map_to_image, reference_points, tracking_errors_px, tracking_summary
from ml.policies.networks import LSTMPolicy
from ml.policies.runtime import Normalization, PolicyModel, file_sha256, save_policy
from ml.policies.targets import bc_loss, keypoint_noise
from sim.episode_store import EpisodeReader

STATS_FRAMES = 512  # frames used to fit the normalization of z
LOG_EVERY = 25
SAMPLES_PER_VIEW = 3  # frames of each episode and camera kept to calibrate the int8 descriptor network
INT8_FILE = "descriptor_int8.onnx"  # beside policy.pt


def needs_for(config: PolicyTrainingConfig) -> set[str]:
    """The batch fields a config's representation trains on (before descriptor images replace the images)."""
    rep = config.representation
    if rep == "gt_3d":
        return {GT_3D}
    if rep == "gt_2d":
        return {GT_2D}
    needs = {RGB}
    if rep == "dd_3d":
        needs.add(DEPTH)
    if rep == "ae" and config.ae_masked:
        needs.add(MASK)
    return needs


@dataclass
class _Parts:
    representation: nn.Module
    net: nn.Module


def _reference_descriptor_set(
    des: np.ndarray, frame: int, episode: PolicyEpisode, config: PolicyTrainingConfig
) -> tuple[torch.Tensor, np.ndarray]:
    """P descriptors spread over the object in `des` (D, h, w), the descriptor image of frame `frame` of the
    first training episode (masked by that frame's label), and their pixels in the recorded image (P, 2)."""
    reader = EpisodeReader(episode.path)
    cam = episode.camera.name
    key = f"ground_truth/cameras/{cam}/label"
    mask = torch.from_numpy(reader.frame(frame, [key])[key] == int(reader.attrs["labels"]["object"]))
    reference = torch.from_numpy(des.astype(np.float32))
    h, w = reference.shape[-2:]
    rows = ((torch.arange(h) + 0.5) * (mask.shape[0] / h)).long()
    cols = ((torch.arange(w) + 0.5) * (mask.shape[1] / w)).long()
    coarse_mask = mask[rows[:, None], cols[None, :]]
    if not coarse_mask.any():
        raise ValueError(f"the object is not visible in frame {frame} of {episode.path} (camera {cam})")
    assert config.reference_erosion is not None, "a resolved config"
    coarse_mask = erode_keeping(coarse_mask, config.reference_erosion, config.keypoints)
    generator = torch.Generator().manual_seed(config.seed)
    uv = farthest_point_pixels(coarse_mask, config.keypoints, generator)
    descriptors = reference[:, uv[:, 1], uv[:, 0]].t().contiguous()
    return descriptors, map_to_image(uv.numpy(), (h, w), (int(mask.shape[0]), int(mask.shape[1])))


def reference_frame_index(config: PolicyTrainingConfig, frames: int) -> int:
    """The frame of the reference episode the descriptor set is sampled from (`reference_frame`, -1 = the last)."""
    frame = config.reference_frame if config.reference_frame >= 0 else frames + config.reference_frame
    if not 0 <= frame < frames:
        raise ValueError(f"reference_frame {config.reference_frame} is outside the reference episode ({frames} frames)")
    return frame


def _keypoint_tracking(
    cfg: PolicyTrainingConfig,
    data: PolicyDataset,
    reference: PolicyEpisode,
    frame: int,
    uv: np.ndarray,
    d_set: torch.Tensor,
) -> dict[str, float]:
    """Tracking error on `data` of the keypoints of the descriptor set sampled at pixels `uv` of frame `frame` of
    `reference` (see ml.policies.keypoint_tracking)."""
    points = reference_points(reference.path, reference.camera.name, uv, frame)
    assert cfg.eta is not None, "a resolved config"
    errors = [
        tracking_errors_px(e.path, e.des, d_set, cfg.eta, points, e.robot) for e in data.episodes if e.des is not None
    ]
    return tracking_summary(errors, points.image_hw[1])


def _z(representation: nn.Module, features: dict[str, Tensor]) -> Tensor:
    """The batch's z: precomputed (see PolicyDataset.precompute_z) or computed from its fields."""
    return features[Z] if Z in features else representation(features)


def _fit_normalization(data: PolicyDataset, representation: nn.Module, rng: np.random.Generator) -> Normalization:
    idx = np.arange(len(data))
    o_robot, action = data.robot_and_action(idx)
    sample = rng.choice(len(data), size=min(STATS_FRAMES, len(data)), replace=False)
    representation.eval()
    with torch.no_grad():
        z = torch.cat([representation(data.features(sample[i : i + 64])) for i in range(0, len(sample), 64)])
    return Normalization.fit(o_robot=o_robot, z=z.numpy(), action=action)


class _Fitter:
    """The loss of one batch, for the MLP (frames) and the LSTM (windows)."""

    def __init__(self, config: PolicyTrainingConfig, parts: _Parts, normalization: Normalization) -> None:
        self.config, self.parts, self.norm = config, parts, normalization
        self.lstm = isinstance(parts.net, LSTMPolicy)
        assert config.action_scale is not None
        self.scale = config.action_scale

    def _inputs(self, data: PolicyDataset, idx: np.ndarray, rng: np.random.Generator | None) -> tuple[Tensor, Tensor]:
        noise = self.config.noise if rng is not None else None
        o_robot, action = data.robot_and_action(idx, rng, noise)
        z = _z(self.parts.representation, data.features(idx))
        if rng is not None and self.config.noise.enabled and self.config.noise.keypoints_px > 0:
            noise = self.config.noise
            shift = keypoint_noise(tuple(z.shape), data.camera.width, data.camera.height, noise.keypoints_px, rng)
            z = z + torch.from_numpy(shift).to(z)
        x = torch.cat([self.norm.apply("z", z), self.norm.apply("o_robot", torch.from_numpy(o_robot).float())], -1)
        return x, torch.from_numpy(action).float()

    def loss(
        self, data: PolicyDataset, idx: np.ndarray, valid: np.ndarray | None, rng: np.random.Generator | None
    ) -> Tensor:
        """Loss of frames idx (B,) or windows idx (B, L) with validity (B, L); noise only when `rng` is given."""
        if not self.lstm:
            x, target = self._inputs(data, idx, rng)
            return bc_loss(self.norm.invert("action", self.parts.net(x)), target, scale=self.scale)
        b, length = idx.shape
        x, target = self._inputs(data, idx.reshape(-1), rng)
        out, _ = self.parts.net(x.reshape(b, length, -1))
        predicted = self.norm.invert("action", out.reshape(b * length, -1))
        weights = torch.from_numpy(np.asarray(valid, np.float32).reshape(-1))
        return bc_loss(predicted, target, weights, scale=self.scale)

    @torch.no_grad()
    def held_out_loss(self, data: PolicyDataset) -> float:
        """Loss without noise over every frame (MLP) or every window (LSTM) of `data`, in eval mode."""
        self.parts.representation.eval()
        self.parts.net.eval()
        total = count = 0.0
        if self.lstm:
            for idx, valid in data.sequential_windows(self.config.sequence_length):
                n = float(valid.sum())
                total += float(self.loss(data, idx, valid, None)) * n
                count += n
        else:
            for start in range(0, len(data), 256):
                idx = np.arange(start, min(start + 256, len(data)))
                total += float(self.loss(data, idx, None, None)) * len(idx)
                count += len(idx)
        self.parts.representation.train()
        self.parts.net.train()
        return total / max(count, 1.0)


def _load(
    paths: list[Path],
    config: PolicyTrainingConfig,
    stride: int,
    descriptor_net: DenseDescriptorNet | None,
    descriptor_sha: str | None,
    cache_dir: Path | None,
    image_size: tuple[int, int] | None,
) -> PolicyDataset:
    needs = needs_for(config)
    episodes = [load_policy_episode(p, config.camera, needs, image_size) for p in paths]
    if config.second_camera is not None:
        for e in episodes:
            e.second = load_policy_episode(e.path, config.second_camera, needs, image_size)
            if e.second.camera.name == e.camera.name:
                raise ValueError(f"second_camera {config.second_camera!r} is the policy's camera; name another")
    if descriptor_net is not None:
        assert descriptor_sha is not None
        for e in episodes:
            for view in (e, e.second):
                if view is not None:
                    _describe_view(view, descriptor_net, descriptor_sha, cache_dir, config)
    for cameras in ([e.camera for e in episodes], [e.second.camera for e in episodes if e.second is not None]):
        sizes = {(c.name, c.width, c.height) for c in cameras}
        if len(sizes) > 1:
            raise ValueError(f"the episodes' policy cameras differ: {sorted(sizes)}")
    return PolicyDataset(episodes, stride=stride)


def _describe_view(
    view: PolicyEpisode, net: DenseDescriptorNet, sha: str, cache_dir: Path | None, config: PolicyTrainingConfig
) -> None:
    """Replace one camera's images of an episode by their (cached) descriptor images, and its robot cells."""
    assert view.rgb is not None
    view.des = cached_descriptors(
        net, sha, view.path, view.camera.name, view.rgb, cache_dir, config.descriptor_resolution
    )
    picks = np.linspace(0, len(view.rgb) - 1, min(SAMPLES_PER_VIEW, len(view.rgb))).round().astype(int)
    view.rgb_samples = view.rgb[picks]  # to calibrate the int8 copy of the network on
    view.rgb = None  # the frozen network never runs during training
    if config.exclude_robot:
        hw = (int(view.des.shape[-2]), int(view.des.shape[-1]))
        view.robot = episode_robot_cells(view.path, view.camera.name, hw)


def _write_int8(net: DenseDescriptorNet, data: PolicyDataset, path: Path) -> tuple[Path, str]:
    """The int8 copy of the frozen network (`ml.descriptors.int8`), calibrated on frames of the policy's cameras."""
    samples = [v.rgb_samples for e in data.episodes for v in (e, e.second) if v is not None]
    write_int8_net(net, calibration_frames([s for s in samples if s is not None]), path)
    return path, file_sha256(path)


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
) -> dict[str, Any]:
    """Train the policy `config` describes; writes `out_dir/policy.pt` (and, with a frozen descriptor network,
    its int8 copy `out_dir/descriptor_int8.onnx`) and returns a summary.

    Args:
        descriptor_model_path: the descriptor model (dd_2d, dd_3d).
        descriptor_set: (P, D) descriptors picked by the user (default: sampled from a reference frame).
        cache_dir: where coarse descriptor images are kept between runs.
    """
    hooks = hooks or TrainingHooks()
    cfg = config.resolve()
    assert cfg.steps and cfg.lr and cfg.lr_decay and cfg.lr_decay_every and cfg.batch_size
    if not train_paths:
        raise ValueError("no training episodes")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    control_rate = float(EpisodeReader(train_paths[0]).attrs.get("control_rate_hz", 10.0))
    stride = max(1, round(control_rate / cfg.lstm_rate_hz)) if cfg.policy == "lstm" else 1

    descriptor_net = frozen_net = None
    sha = None
    descriptor_size = None
    if cfg.uses_descriptors:
        if descriptor_model_path is None:
            raise ValueError(f"{cfg.representation} needs a descriptor model")
        descriptor_model = load_descriptor_model(descriptor_model_path)
        descriptor_net, descriptor_size = descriptor_model.net, descriptor_model.image_size
        sha = file_sha256(descriptor_model_path)
        if cfg.frozen_descriptors:
            frozen_net = descriptor_net.requires_grad_(False)
    t_load = time.perf_counter()
    # Descriptor networks see the images at the size they were trained on; the other encoders at cfg.image_size.
    image_size = descriptor_size if cfg.uses_descriptors else cfg.image_size
    train = _load(train_paths, cfg, stride, frozen_net, sha, cache_dir, image_size)
    held_out = _load(eval_paths, cfg, stride, frozen_net, sha, cache_dir, image_size) if eval_paths else None
    hooks.log(f"loaded {len(train)} frames of {len(train_paths)} episodes in {time.perf_counter() - t_load:.1f}s")
    int8 = None
    if frozen_net is not None and cfg.int8_copy:
        out_dir.mkdir(parents=True, exist_ok=True)
        int8 = _write_int8(frozen_net, train, out_dir / INT8_FILE)
        hooks.log(f"int8 descriptor network written ({len(train.episodes)} episodes' frames calibrate it)")

    d_set = second_set = None
    tracking: dict[str, float] | None = None
    if cfg.uses_descriptors and cfg.descriptor_mode != "pretrained_channels":
        if descriptor_set is not None:
            d_set = torch.as_tensor(descriptor_set, dtype=torch.float32)
            second_set = d_set.clone() if cfg.second_camera is not None else None  # descriptors are view-invariant
        elif resume is not None:
            d_set = torch.as_tensor(resume["descriptor_set"], dtype=torch.float32)
            if resume.get("second_descriptor_set") is not None:
                second_set = torch.as_tensor(resume["second_descriptor_set"], dtype=torch.float32)
        else:
            first = train.episodes[0]
            frame = reference_frame_index(cfg, len(first))
            if first.des is not None:  # frozen network: the cached descriptor images
                reference = first.des[frame]
            else:  # dense: the network's own descriptor image of the reference frame
                assert first.rgb is not None and descriptor_net is not None
                rgb = first.rgb[frame : frame + 1]
                reference = episode_descriptors(descriptor_net, rgb, cfg.descriptor_resolution)[0]
            d_set, reference_uv = _reference_descriptor_set(reference, frame, first, cfg)
            if first.second is not None:
                assert first.second.des is not None, "a second camera goes with a frozen network"
                second_set, _ = _reference_descriptor_set(first.second.des[frame], frame, first.second, cfg)
            if first.des is not None and cfg.representation == "dd_2d":
                check = held_out if held_out is not None else PolicyDataset(train.episodes[1:] or train.episodes)
                tracking = _keypoint_tracking(cfg, check, first, frame, reference_uv, d_set)
                hooks.log(
                    f"descriptor-set keypoints vs ground truth on {len(check.episodes)} episode(s): "
                    f"median {tracking['median_px']:.1f} px, 90 % {tracking['p90_px']:.1f} px"
                )
    encoder = None
    pretrain_steps = cfg.ae_pretrain_steps if cfg.representation == "ae" else 0  # counted in the progress
    if cfg.representation == "ae":
        encoder = _pretrain_autoencoder(cfg, train, resume, hooks, pretrain_steps + cfg.steps)
    representation = make_representation(
        cfg, train.camera, descriptor_net, d_set, encoder, train.second_camera, second_set
    )
    if resume is not None:
        representation.load_state_dict(resume["representation"])
        normalization = Normalization.from_json(resume["normalization"], Path("checkpoint"))
    else:
        normalization = _fit_normalization(train, representation, rng)
    net = make_net(cfg, int(normalization.stats["z"][0].shape[0]))
    if not any(p.requires_grad for p in representation.parameters()):
        representation.eval()
        for data in (train, held_out):
            if data is not None:
                data.precompute_z(representation)
        hooks.log("the representation has nothing to train: z computed once per frame")
    parts = _Parts(representation, net)
    params = list(net.parameters()) + [p for p in representation.parameters() if p.requires_grad]
    optimizer = torch.optim.RMSprop(params, lr=cfg.lr, alpha=0.9)
    schedule = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_decay_every, gamma=cfg.lr_decay)
    start = 0
    if resume is not None:
        net.load_state_dict(resume["net"])
        optimizer.load_state_dict(resume["optimizer"])
        schedule.load_state_dict(resume["schedule"])
        rng.bit_generator.state = resume["rng"]
        torch.set_rng_state(resume["torch_rng"])
        start = int(resume["step"])
        hooks.log(f"resumed policy training at step {start}")
    fitter = _Fitter(cfg, parts, normalization)

    def state(step: int) -> dict[str, Any]:
        return {
            "step": step,
            "net": net.state_dict(),
            "representation": representation.state_dict(),
            "optimizer": optimizer.state_dict(),
            "schedule": schedule.state_dict(),
            "rng": rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "normalization": normalization.to_json(),
            "descriptor_set": None if d_set is None else d_set.tolist(),
            "second_descriptor_set": None if second_set is None else second_set.tolist(),
            "encoder": None if encoder is None else encoder.state_dict(),
        }

    representation.train()
    net.train()
    losses: list[float] = []
    held_out_loss = None
    started = time.perf_counter()
    for step in range(start, cfg.steps):
        hooks.check(lambda step=step: state(step))
        if fitter.lstm:
            idx, valid = train.sample_windows(rng, cfg.batch_size, cfg.sequence_length)
            loss = fitter.loss(train, idx, valid, rng)
        else:
            loss = fitter.loss(train, train.sample_frames(rng, cfg.batch_size), None, rng)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        optimizer.step()
        schedule.step()
        losses.append(float(loss.detach()))
        last = step + 1 == cfg.steps
        metrics: dict[str, float] = {"progress": (pretrain_steps + step + 1) / (pretrain_steps + cfg.steps)}
        if (step + 1) % LOG_EVERY == 0 or last:
            metrics["loss"] = float(np.mean(losses[-LOG_EVERY:]))
            metrics["lr"] = float(schedule.get_last_lr()[0])
        if held_out is not None and ((step + 1) % cfg.eval_every == 0 or last):
            held_out_loss = fitter.held_out_loss(held_out)
            metrics["held_out_loss"] = held_out_loss
        hooks.on_metrics(step, metrics)
        if (step + 1) % cfg.checkpoint_every == 0 and not last:
            hooks.save_state(step + 1, state(step + 1))
    elapsed = time.perf_counter() - started
    representation.eval()
    net.eval()
    model = PolicyModel(
        config=cfg,
        representation=representation,
        net=net,
        normalization=normalization,
        camera=train.camera,
        object_name=_object_of(train_paths[0]),
        control_rate_hz=control_rate,
        descriptor_net=frozen_net,
        descriptor_model_path=descriptor_model_path if cfg.uses_descriptors else None,
        second_camera=train.second_camera,
        int8_descriptor=int8,
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    path = save_policy(model, out_dir / "policy.pt")
    return {
        "model_path": str(path),
        "method": cfg.method,
        "steps": cfg.steps,
        "train_frames": len(train),
        "held_out_frames": 0 if held_out is None else len(held_out),
        "final_loss": float(np.mean(losses[-LOG_EVERY:])) if losses else None,
        "held_out_loss": held_out_loss,
        "steps_per_second": (cfg.steps - start) / elapsed if elapsed > 0 else None,
        "descriptor_set": None if d_set is None else d_set.tolist(),
        "keypoint_tracking": tracking,
    }


def _object_of(path: Path) -> str:
    from sim.tasks import paper_tasks

    task = str(EpisodeReader(path).attrs["task"])
    return paper_tasks()[task][0].object


def _pretrain_autoencoder(
    cfg: PolicyTrainingConfig,
    train: PolicyDataset,
    resume: dict[str, Any] | None,
    hooks: TrainingHooks,
    total_steps: int,
) -> Any:
    """The AE baseline's encoder: pre-trained on the training images (masked reconstruction when asked);
    `total_steps` (pre-training and policy) is what its progress counts against."""
    from ml.policies.spatial_softmax import SpatialSoftmaxEncoder, pretrain_autoencoder

    if resume is not None and resume.get("encoder") is not None:
        encoder = SpatialSoftmaxEncoder(feature_points=cfg.keypoints)
        encoder.load_state_dict(resume["encoder"])
        return encoder
    images = np.concatenate([e.rgb for e in train.episodes if e.rgb is not None])
    masks = np.concatenate([e.mask for e in train.episodes if e.mask is not None]) if cfg.ae_masked else None
    hooks.log(f"pre-training the autoencoder on {len(images)} images for {cfg.ae_pretrain_steps} steps")

    def on_step(step: int, loss: float) -> None:
        if (step + 1) % LOG_EVERY == 0:
            hooks.on_metrics(step, {"ae_loss": loss, "progress": (step + 1) / total_steps})

    auto = pretrain_autoencoder(
        images, masks, cfg.ae_pretrain_steps, seed=cfg.seed, feature_points=cfg.keypoints, on_step=on_step
    )
    return auto.encoder
