"""The demonstrations a policy trains on: the fields its representation needs, with a frozen descriptor network's
(cached) descriptor images in place of the camera images, and the int8 copy of that network."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ml.correspondence.robot_cells import episode_robot_cells
from ml.descriptors.cache import cached_descriptors
from ml.descriptors.int8 import calibration_frames, write_int8_net
from ml.descriptors.network import DenseDescriptorNet
from ml.policies.config import PolicyTrainingConfig
from ml.policies.data import DEPTH, GT_2D, GT_3D, MASK, RGB, PolicyDataset, PolicyEpisode, load_policy_episode
from ml.policies.representation_configs import Autoencoder, DescriptorKeypoints
from ml.policies.runtime import file_sha256

SAMPLES_PER_VIEW = 3  # frames of each episode and camera kept to calibrate the int8 descriptor network


def needs_for(config: PolicyTrainingConfig) -> set[str]:
    """The batch fields a config's representation trains on (before descriptor images replace the images)."""
    rep = config.representation
    if not rep.uses_camera_images:
        return {GT_3D if rep.three_d else GT_2D}
    needs = {RGB}
    if rep.three_d:
        needs.add(DEPTH)  # dd_3d back-projects its keypoints
    if isinstance(rep, Autoencoder) and rep.ae_masked:
        needs.add(MASK)
    return needs


def load_dataset(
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
    dd = config.descriptor_keypoints
    if dd is not None and dd.second_camera is not None:
        for e in episodes:
            e.second = load_policy_episode(e.path, dd.second_camera, needs, image_size)
            if e.second.camera.name == e.camera.name:
                raise ValueError(f"second_camera {dd.second_camera!r} is the policy's camera; name another")
    if descriptor_net is not None:
        assert descriptor_sha is not None and dd is not None, "a frozen descriptor network goes with dd_2d / dd_3d"
        for e in episodes:
            for view in (e, e.second):
                if view is not None:
                    _describe_view(view, descriptor_net, descriptor_sha, cache_dir, dd)
    for cameras in ([e.camera for e in episodes], [e.second.camera for e in episodes if e.second is not None]):
        sizes = {(c.name, c.width, c.height) for c in cameras}
        if len(sizes) > 1:
            raise ValueError(f"the episodes' policy cameras differ: {sorted(sizes)}")
    return PolicyDataset(episodes, stride=stride)


def _describe_view(
    view: PolicyEpisode, net: DenseDescriptorNet, sha: str, cache_dir: Path | None, rep: DescriptorKeypoints
) -> None:
    """Replace one camera's images of an episode by their (cached) descriptor images, and its robot cells."""
    assert view.rgb is not None
    view.des = cached_descriptors(net, sha, view.path, view.camera.name, view.rgb, cache_dir, rep.descriptor_resolution)
    picks = np.linspace(0, len(view.rgb) - 1, min(SAMPLES_PER_VIEW, len(view.rgb))).round().astype(int)
    view.rgb_samples = view.rgb[picks]  # to calibrate the int8 copy of the network on
    view.rgb = None  # the frozen network never runs during training
    if rep.exclude_robot:
        hw = (int(view.des.shape[-2]), int(view.des.shape[-1]))
        view.robot = episode_robot_cells(view.path, view.camera.name, hw)


def write_int8(net: DenseDescriptorNet, data: PolicyDataset, path: Path) -> tuple[Path, str]:
    """The int8 copy of the frozen network (`ml.descriptors.int8`), calibrated on frames of the policy's cameras."""
    samples = [v.rgb_samples for e in data.episodes for v in (e, e.second) if v is not None]
    write_int8_net(net, calibration_frames([s for s in samples if s is not None]), path)
    return path, file_sha256(path)
