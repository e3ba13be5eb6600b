"""The behaviour-cloning loss of a batch (MLP frames, LSTM windows), with noise augmentation, and the held-out
loss; the normalization of z, o_robot and the action fitted on the training frames.

Batches are gathered on the CPU and copied to the device the networks are on (`ml.device`); a representation that
trains runs there under the device's autocast, and the policy network and the loss in float32.

Over several ranks (`Fitter.over_ranks`) every rank draws the step's whole batch, its robot observations, targets
and noise from the same stream, and forwards only its share (`Ranks.share`) through the representation and the
network under DistributedDataParallel; each rank's loss is its term of the batch's loss (the mean over the ranks,
`ml.distributed.weighted_mean`), so the averaged gradient is the one process's with the whole batch.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn

from ml.device import autocast, module_device, to_device
from ml.distributed import RankGroup, weighted_mean
from ml.policies.config import PolicyTrainingConfig
from ml.policies.data import PolicyDataset, Z
from ml.policies.networks import LSTMPolicy
from ml.policies.runtime import Normalization
from ml.policies.targets import bc_per_sample, keypoint_noise
from ml.split_batch import split_over_ranks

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
    data: PolicyDataset,
    representation: nn.Module,
    rng: np.random.Generator,
    device: torch.device | None = None,
    z_one_scale: bool = False,
) -> Normalization:
    """Mean and std of z (on a sample of frames, computed on `device`, default the representation's), o_robot and
    the action (on every frame); with `z_one_scale` all of z's columns share one std (Normalization.fit)."""
    device = device or module_device(representation)
    idx = np.arange(len(data))
    o_robot, action = data.robot_and_action(idx)
    sample = rng.choice(len(data), size=min(STATS_FRAMES, len(data)), replace=False)
    representation.eval()
    with torch.no_grad():
        z = [representation(features_on(data, sample[i : i + 64], device)).cpu() for i in range(0, len(sample), 64)]
    one_scale = ("z",) if z_one_scale else ()
    return Normalization.fit(one_scale, o_robot=o_robot, z=torch.cat(z).numpy(), action=action)


class PolicyForward(nn.Module):
    """The representation and the policy network as one module, what a training step forwards (and DDP wraps):
    a batch's fields, robot observations and keypoint noise -> its predicted actions (N, 7)."""

    def __init__(self, parts: Parts, normalization: Normalization, device: torch.device) -> None:
        super().__init__()
        self.representation, self.net = parts.representation, parts.net
        self.norm, self.device = normalization, device

    def net_input(self, z: Tensor, robot: Tensor, shift: Tensor | None) -> Tensor:
        """The network's normalized input [z (+ keypoint noise), o_robot] (N, Z + 13)."""
        if shift is not None:
            z = z + shift.to(z)
        return torch.cat([self.norm.apply("z", z), self.norm.apply("o_robot", robot)], -1)

    def forward(self, features: dict[str, Tensor], robot: Tensor, shift: Tensor | None, windows: int | None) -> Tensor:
        """Frames (MLP), or `windows` windows of frames laid out one window after the other (LSTM)."""
        x = self.net_input(_z(self.representation, features, self.device), robot, shift)
        if windows is None:
            return self.norm.invert("action", self.net(x))
        out, _ = self.net(x.reshape(windows, -1, x.shape[-1]))
        return self.norm.invert("action", out.reshape(-1, out.shape[-1]))


class Fitter:
    """The loss of one batch, for the MLP (frames) and the LSTM (windows)."""

    def __init__(
        self,
        config: PolicyTrainingConfig,
        parts: Parts,
        normalization: Normalization,
        device: torch.device | None = None,
        group: RankGroup | None = None,
    ) -> None:
        """`device`: where the batches go (default: where the policy network is); `group`: the ranks the training
        steps are split over (`over_ranks`)."""
        self.config, self.parts, self.norm = config, parts, normalization
        self.device = device or module_device(parts.net)
        self.lstm = isinstance(parts.net, LSTMPolicy)
        assert config.action_scale is not None
        self.scale = config.action_scale
        self.group = group
        self.model = PolicyForward(parts, normalization, self.device)
        self.stepper: nn.Module = self.model  # what a training step forwards
        self.split = False

    @contextmanager
    def over_ranks(self) -> Iterator[None]:
        """Training steps inside take this rank's share of each batch, the batch-wide layers split over the ranks
        (`ml.split_batch`), under DDP over several (alone: the whole batch, Dropout drawn the same way)."""
        with split_over_ranks(self.model, self.group) as stepper:
            self.stepper, self.split = stepper, True
            try:
                yield
            finally:
                self.stepper, self.split = self.model, False

    def _floats(self, array: np.ndarray) -> Tensor:
        return to_device(torch.from_numpy(array).float(), self.device)

    def _draws(
        self, data: PolicyDataset, idx: np.ndarray, rng: np.random.Generator | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """o_robot (N, 13), the target actions (N, 7) and the keypoint noise (N, Z) or None of frames idx (N,),
        with noise only when `rng` is given."""
        noise = self.config.noise if rng is not None else None
        o_robot, action = data.robot_and_action(idx, rng, noise)
        shift = None
        if rng is not None and self.config.noise.enabled and self.config.noise.keypoints_px > 0:
            z_dim = int(self.norm.stats["z"][0].shape[0])
            px = self.config.noise.keypoints_px
            shift = keypoint_noise((len(idx), z_dim), data.camera.width, data.camera.height, px, rng)
        return o_robot, action, shift

    def _inputs(self, data: PolicyDataset, idx: np.ndarray, rng: np.random.Generator | None) -> tuple[Tensor, Tensor]:
        """The network's input (N, Z + 13) and the target actions (N, 7) of frames idx (N,)."""
        o_robot, action, shift = self._draws(data, idx, rng)
        z = _z(self.parts.representation, features_on(data, idx, self.device), self.device)
        noise = None if shift is None else to_device(torch.from_numpy(shift), self.device)
        return self.model.net_input(z, self._floats(o_robot), noise), self._floats(action)

    def loss(
        self, data: PolicyDataset, idx: np.ndarray, valid: np.ndarray | None, rng: np.random.Generator | None
    ) -> Tensor:
        """Loss of frames idx (B,) or windows idx (B, L) with validity (B, L); noise only when `rng` is given.
        Inside `over_ranks`, idx is the step's whole batch (every rank draws it) and the value this rank's term of
        its loss: this rank forwards its share, and the ranks' terms average to the batch's loss."""
        split = self.split and self.group is not None and self.group.ranks.world_size > 1
        share = self.group.ranks.share(len(idx)) if split and self.group is not None else range(len(idx))
        return self._loss(data, idx, valid, rng, self.stepper, share, self.group if split else None)

    def _loss(
        self,
        data: PolicyDataset,
        idx: np.ndarray,
        valid: np.ndarray | None,
        rng: np.random.Generator | None,
        model: nn.Module,
        share: range,
        group: RankGroup | None,
    ) -> Tensor:
        """The loss of the `share` of the batch idx that `model` forwards (all of the random draws are made)."""
        per_row = idx.shape[1] if self.lstm else 1
        flat = idx.reshape(-1)
        o_robot, action, shift = self._draws(data, flat, rng)
        rows = slice(share.start * per_row, share.stop * per_row)
        noise = None if shift is None else to_device(torch.from_numpy(shift[rows]), self.device)
        features = features_on(data, flat[rows], self.device)
        predicted = model(features, self._floats(o_robot[rows]), noise, len(share) if self.lstm else None)
        per_sample = bc_per_sample(predicted, self._floats(action[rows]), self.scale)
        if valid is None:
            return per_sample.mean()
        weights = self._floats(np.asarray(valid, np.float32).reshape(-1)[rows])
        return weighted_mean((per_sample * weights).sum(), weights.sum(), group, minimum=1.0)

    @torch.no_grad()
    def held_out_loss(self, data: PolicyDataset) -> float:
        """Loss without noise over every frame (MLP) or every window (LSTM) of `data`, in eval mode. Inside
        `over_ranks` the ranks share it out: each computes every world-size-th chunk, and the sums are all-reduced."""
        split = self.split and self.group is not None and self.group.ranks.world_size > 1
        rank, world = (self.group.ranks.rank, self.group.ranks.world_size) if split and self.group else (0, 1)
        self.parts.representation.eval()
        self.parts.net.eval()
        if self.lstm:
            chunks = data.sequential_windows(self.config.sequence_length)
        else:
            chunks = [(np.arange(i, min(i + 256, len(data))), None) for i in range(0, len(data), 256)]
        total = count = 0.0
        for idx, valid in chunks[rank::world]:
            n = float(valid.sum()) if valid is not None else float(len(idx))
            total += float(self._loss(data, idx, valid, None, self.model, range(len(idx)), None)) * n
            count += n
        if split:
            sums = torch.tensor([total, count], dtype=torch.float64)
            dist.all_reduce(sums)
            total, count = (float(v) for v in sums.tolist())
        self.parts.representation.train()
        self.parts.net.train()
        return total / max(count, 1.0)
