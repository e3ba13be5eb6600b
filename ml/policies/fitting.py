"""The behaviour-cloning loss of a batch (MLP frames, LSTM windows), with noise augmentation, and the held-out
loss; the normalization of z, o_robot and the action fitted on the training frames.

Batches are gathered on the CPU and copied to the device the networks are on (`ml.device`); a representation that
trains runs there under the device's autocast, and the policy network and the loss in float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from ml.device import autocast, module_device, to_device
from ml.policies.config import PolicyTrainingConfig
from ml.policies.data import PolicyDataset, Z
from ml.policies.networks import LSTMPolicy
from ml.policies.runtime import Normalization
from ml.policies.targets import bc_loss, keypoint_noise

STATS_FRAMES = 512  # frames used to fit the normalization of z


@dataclass
class Parts:
    representation: nn.Module
    net: nn.Module


def features_on(data: PolicyDataset, idx: np.ndarray, device: torch.device) -> dict[str, Tensor]:
    """`data.features(idx)`, each tensor on `device`."""
    return {name: to_device(value, device) for name, value in data.features(idx).items()}


def _z(representation: nn.Module, features: dict[str, Tensor], device: torch.device) -> Tensor:
    """The batch's z in float32: precomputed (see PolicyDataset.precompute_z) or computed from its fields under the
    device's autocast."""
    if Z in features:
        return features[Z]
    with autocast(device):
        z = representation(features)
    return z.float()


def fit_normalization(
    data: PolicyDataset, representation: nn.Module, rng: np.random.Generator, device: torch.device | None = None
) -> Normalization:
    """Mean and std of z (on a sample of frames, computed on `device`, default the representation's), o_robot and
    the action (on every frame)."""
    device = device or module_device(representation)
    idx = np.arange(len(data))
    o_robot, action = data.robot_and_action(idx)
    sample = rng.choice(len(data), size=min(STATS_FRAMES, len(data)), replace=False)
    representation.eval()
    with torch.no_grad():
        z = [representation(features_on(data, sample[i : i + 64], device)).cpu() for i in range(0, len(sample), 64)]
    return Normalization.fit(o_robot=o_robot, z=torch.cat(z).numpy(), action=action)


class Fitter:
    """The loss of one batch, for the MLP (frames) and the LSTM (windows)."""

    def __init__(
        self,
        config: PolicyTrainingConfig,
        parts: Parts,
        normalization: Normalization,
        device: torch.device | None = None,
    ) -> None:
        """`device`: where the batches go (default: where the policy network is)."""
        self.config, self.parts, self.norm = config, parts, normalization
        self.device = device or module_device(parts.net)
        self.lstm = isinstance(parts.net, LSTMPolicy)
        assert config.action_scale is not None
        self.scale = config.action_scale

    def _inputs(self, data: PolicyDataset, idx: np.ndarray, rng: np.random.Generator | None) -> tuple[Tensor, Tensor]:
        noise = self.config.noise if rng is not None else None
        o_robot, action = data.robot_and_action(idx, rng, noise)
        z = _z(self.parts.representation, features_on(data, idx, self.device), self.device)
        if rng is not None and self.config.noise.enabled and self.config.noise.keypoints_px > 0:
            noise = self.config.noise
            shift = keypoint_noise(tuple(z.shape), data.camera.width, data.camera.height, noise.keypoints_px, rng)
            z = z + to_device(torch.from_numpy(shift), self.device).to(z)
        robot = to_device(torch.from_numpy(o_robot).float(), self.device)
        x = torch.cat([self.norm.apply("z", z), self.norm.apply("o_robot", robot)], -1)
        return x, to_device(torch.from_numpy(action).float(), self.device)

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
        weights = to_device(torch.from_numpy(np.asarray(valid, np.float32).reshape(-1)), self.device)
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
