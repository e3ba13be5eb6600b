"""The descriptor set a dd_2d / dd_3d policy's keypoints use: picked by the user, kept by a checkpoint, or sampled
over the object in a reference frame of the first training episode; and how well its keypoints track the object."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from ml.descriptors.cache import episode_descriptors
from ml.descriptors.descriptor_set import erode_keeping, farthest_point_pixels
from ml.descriptors.network import DenseDescriptorNet
from ml.policies.config import PolicyTrainingConfig
from ml.policies.data import PolicyDataset, PolicyEpisode
from ml.policies.keypoint_tracking import (
    map_to_image,
    reference_points,
    tracking_errors_m,
    tracking_errors_px,
    tracking_summary,
    tracking_summary_3d,
)
from ml.policies.keypoints import kernel_spread
from ml.policies.representation_configs import DescriptorKeypoints
from ml.training_loop import TrainingHooks
from sim.episode_reader import EpisodeReader

SPREAD_FRAMES = 400  # training frames, spread evenly over the episodes, on which candidate kernels are compared


def reference_descriptor_set(
    des: np.ndarray,
    frame: int,
    episode: PolicyEpisode,
    rep: DescriptorKeypoints,
    seed: int,
    training: Sequence[PolicyEpisode] = (),
) -> tuple[torch.Tensor, np.ndarray]:
    """P descriptors spread over the object in `des` (D, h, w), the descriptor image of frame `frame` of the
    first training episode (masked by that frame's label), and their pixels in the recorded image (P, 2).

    With `sharpest_fraction` under 1, only the reference cells whose correspondence kernels are the sharpest over
    frames of `training` (the same camera's views, with their descriptor images) are sampled from."""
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
    assert rep.reference_erosion is not None, "a resolved config"
    coarse_mask = erode_keeping(coarse_mask, rep.reference_erosion, rep.keypoints)
    if rep.sharpest_fraction < 1:
        coarse_mask = sharpest_cells(reference, coarse_mask, rep, training)
    generator = torch.Generator().manual_seed(seed)
    uv = farthest_point_pixels(coarse_mask, rep.keypoints, generator)
    descriptors = reference[:, uv[:, 1], uv[:, 0]].t().contiguous()
    return descriptors, map_to_image(uv.numpy(), (h, w), (int(mask.shape[0]), int(mask.shape[1])))


def sharpest_cells(
    reference: torch.Tensor, mask: torch.Tensor, rep: DescriptorKeypoints, training: Sequence[PolicyEpisode]
) -> torch.Tensor:
    """The cells of `mask` (h, w) whose descriptors in `reference` (D, h, w) have the least spread kernels, on
    average over at most SPREAD_FRAMES frames of `training`: `sharpest_fraction` of them, and at least P."""
    views = [(e.des, e.robot if rep.exclude_robot else None) for e in training if e.des is not None]
    if not views:
        raise ValueError("sharpest_fraction needs the training episodes' descriptor images (a fixed or optimized set)")
    assert rep.eta is not None, "a resolved config"
    every = max(1, -(-sum(len(images) for images, _ in views) // SPREAD_FRAMES))
    cells = torch.nonzero(mask)  # (K, 2) as (row, col)
    candidates = reference[:, cells[:, 0], cells[:, 1]].t().contiguous()
    spread = torch.zeros(len(cells))
    frames = 0
    for images, robot_cells in views:
        des = torch.from_numpy(np.ascontiguousarray(images[::every], dtype=np.float32))
        robot = None if robot_cells is None else torch.from_numpy(robot_cells[::every])
        spread += kernel_spread(des, candidates, rep.eta, robot).sum(dim=0)
        frames += len(des)
    keep = max(rep.keypoints, int(np.ceil(rep.sharpest_fraction * len(cells))))
    sharpest = cells[torch.argsort(spread / frames)[:keep]]
    out = torch.zeros_like(mask)
    out[sharpest[:, 0], sharpest[:, 1]] = True
    return out


def reference_frame_index(rep: DescriptorKeypoints, frames: int) -> int:
    """The frame of the reference episode the descriptor set is sampled from (`reference_frame`, -1 = the last)."""
    frame = rep.reference_frame if rep.reference_frame >= 0 else frames + rep.reference_frame
    if not 0 <= frame < frames:
        raise ValueError(f"reference_frame {rep.reference_frame} is outside the reference episode ({frames} frames)")
    return frame


def keypoint_tracking(
    rep: DescriptorKeypoints,
    data: PolicyDataset,
    reference: PolicyEpisode,
    frame: int,
    uv: np.ndarray,
    d_set: torch.Tensor,
) -> dict[str, float]:
    """Tracking error on `data` of the keypoints of the descriptor set sampled at pixels `uv` of frame `frame` of
    `reference` (see ml.policies.keypoint_tracking)."""
    points = reference_points(reference.path, reference.camera.name, uv, frame)
    assert rep.eta is not None, "a resolved config"
    measure = tracking_errors_m if rep.three_d else tracking_errors_px
    errors = [measure(e.path, e.des, d_set, rep.eta, points, e.robot) for e in data.episodes if e.des is not None]
    return tracking_summary_3d(errors) if rep.three_d else tracking_summary(errors, points.image_hw[1])


def choose_descriptor_sets(
    cfg: PolicyTrainingConfig,
    train: PolicyDataset,
    held_out: PolicyDataset | None,
    descriptor_net: DenseDescriptorNet | None,
    picked: np.ndarray | None,
    resume: dict[str, Any] | None,
    hooks: TrainingHooks,
) -> tuple[torch.Tensor | None, torch.Tensor | None, dict[str, float] | None]:
    """(the policy camera's set, the second camera's set, the keypoints' tracking on held-out frames): the user's
    pick, else the checkpoint's, else sampled from the reference frame of the first training episode."""
    rep = cfg.descriptor_keypoints
    if rep is None or rep.descriptor_mode == "pretrained_channels":
        return None, None, None
    if picked is not None:
        d_set = torch.as_tensor(picked, dtype=torch.float32)
        return d_set, d_set.clone() if rep.second_camera is not None else None, None  # view-invariant descriptors
    if resume is not None:
        second = resume.get("second_descriptor_set")
        return (
            torch.as_tensor(resume["descriptor_set"], dtype=torch.float32),
            None if second is None else torch.as_tensor(second, dtype=torch.float32),
            None,
        )
    first = train.episodes[0]
    frame = reference_frame_index(rep, len(first))
    if first.des is not None:  # frozen network: the cached descriptor images
        reference = first.des[frame]
    else:  # dense: the network's own descriptor image of the reference frame
        assert first.rgb is not None and descriptor_net is not None
        reference = episode_descriptors(descriptor_net, first.rgb[frame : frame + 1], rep.descriptor_resolution)[0]
    d_set, reference_uv = reference_descriptor_set(reference, frame, first, rep, cfg.seed, train.episodes)
    second_set = None
    if first.second is not None:
        assert first.second.des is not None, "a second camera goes with a frozen network"
        seconds = [e.second for e in train.episodes if e.second is not None]
        second_set, _ = reference_descriptor_set(first.second.des[frame], frame, first.second, rep, cfg.seed, seconds)
    tracking = None
    if first.des is not None:
        check = held_out if held_out is not None else PolicyDataset(train.episodes[1:] or train.episodes)
        tracking = keypoint_tracking(rep, check, first, frame, reference_uv, d_set)
        unit = "mm" if rep.three_d else "px"
        hooks.log(
            f"descriptor-set keypoints vs ground truth on {len(check.episodes)} episode(s): "
            f"median {tracking[f'median_{unit}']:.1f} {unit}, 90 % {tracking[f'p90_{unit}']:.1f} {unit}"
        )
    return d_set, second_set, tracking
