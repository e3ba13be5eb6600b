"""The AE and E2E baselines' visual model: a conv net with a channel-wise spatial softmax [Levine 2016, Finn 2016].

Three convolutions (7x7 stride 2, then 5x5, the last one to K channels) give K feature maps; a spatial softmax with a
learnable temperature turns each into its expected (u, v), mapped to [-1, 1] by the feature map size. The deep
spatial autoencoder (Finn et al.) decodes the 2K coordinates with one linear layer into a downsampled grayscale
image; it is pretrained here and then frozen (AE) or fine-tuned with the policy. E2E trains the encoder alone.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ml.device import autocast, full_precision, prepare_module, to_device
from ml.distributed import RankGroup, rank_mean, weighted_mean
from ml.policies.keypoints import channel_spatial_expectation_2d
from ml.split_batch import split_over_ranks

# ITU-R BT.601 luma weights for the grayscale reconstruction target.
_LUMA = (0.299, 0.587, 0.114)


def normalize_feature_points(uv: Tensor, feature_hw: tuple[int, int]) -> Tensor:
    """Feature-map pixel coordinates (..., 2) as (u, v) -> [-1, 1] per axis, pixel centres: (u + 0.5) / W * 2 - 1."""
    h, w = feature_hw
    size = torch.tensor([w, h], dtype=uv.dtype, device=uv.device)
    return (uv + 0.5) / size * 2 - 1


class SpatialSoftmaxEncoder(nn.Module):
    """RGB (B, 3, H, W) in [0, 1] -> K feature points (B, 2K) in [-1, 1], flattened as [u0, v0, u1, v1, ...]."""

    def __init__(self, feature_points: int = 16, channels: tuple[int, ...] = (64, 32)) -> None:
        super().__init__()
        if feature_points < 1:
            raise ValueError(f"feature_points must be >= 1, got {feature_points}")
        if not channels or any(c < 1 for c in channels):
            raise ValueError(f"channels must be a non-empty tuple of positive ints, got {channels}")
        self.feature_points = feature_points
        layers: list[nn.Module] = []
        c_in = 3
        for i, c_out in enumerate(channels):
            # Only the first conv downsamples (Levine et al.). Replicate padding keeps the size without giving the net
            # a position cue: with zero padding it learns image-independent peaks at the border and the softmax
            # saturates there (the points collapse to constants and their gradients vanish).
            kernel, stride = (7, 2) if i == 0 else (5, 1)
            layers += [
                nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, padding_mode="replicate"),
                nn.ReLU(inplace=True),
            ]
            c_in = c_out
        layers.append(nn.Conv2d(c_in, feature_points, 5, padding=2, padding_mode="replicate"))
        self.features = nn.Sequential(*layers)
        self.log_temperature = nn.Parameter(torch.zeros(()))  # temperature = exp(.) = 1.0 at init

    @property
    def out_dim(self) -> int:
        """Length of the feature vector: 2 * feature_points."""
        return 2 * self.feature_points

    @property
    def temperature(self) -> Tensor:
        """The spatial softmax temperature (a positive scalar)."""
        return self.log_temperature.exp()

    def feature_maps(self, rgb: Tensor) -> Tensor:
        """Pre-softmax feature maps (B, K, h, w) of RGB (B, 3, H, W) in [0, 1]."""
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"expected RGB images (B, 3, H, W), got {tuple(rgb.shape)}")
        return self.features(rgb - 0.5)

    def points_from_features(self, features: Tensor) -> Tensor:
        """Spatial softmax of feature maps (B, K, h, w) -> feature points (B, 2K) in [-1, 1], in float32."""
        with full_precision(features):
            uv = channel_spatial_expectation_2d(features.float(), self.temperature)  # (B, K, 2), feature-map pixels
            uv = normalize_feature_points(uv, (features.shape[-2], features.shape[-1]))
        return uv.reshape(uv.shape[0], -1)

    def forward(self, rgb: Tensor) -> Tensor:
        """RGB (B, 3, H, W) in [0, 1] -> feature points (B, 2K) in [-1, 1]."""
        return self.points_from_features(self.feature_maps(rgb))


class SpatialAutoencoder(nn.Module):
    """Deep spatial autoencoder: encoder feature points -> one linear layer -> grayscale image of recon_size."""

    def __init__(
        self,
        feature_points: int = 16,
        recon_size: tuple[int, int] = (40, 30),
        channels: tuple[int, ...] = (64, 32),
    ) -> None:
        """recon_size is (width, height) of the reconstructed grayscale image."""
        super().__init__()
        if min(recon_size) < 1:
            raise ValueError(f"recon_size must be positive (width, height), got {recon_size}")
        self.recon_size = (int(recon_size[0]), int(recon_size[1]))
        self.encoder = SpatialSoftmaxEncoder(feature_points, channels)
        self.decoder = nn.Linear(self.encoder.out_dim, self.recon_size[0] * self.recon_size[1])

    def decode(self, points: Tensor) -> Tensor:
        """Feature points (B, 2K) -> reconstruction (B, 1, h, w) in (0, 1)."""
        w, h = self.recon_size
        return torch.sigmoid(self.decoder(points)).reshape(points.shape[0], 1, h, w)

    def forward(self, rgb: Tensor) -> tuple[Tensor, Tensor]:
        """RGB (B, 3, H, W) in [0, 1] -> (feature points (B, 2K), reconstruction (B, 1, h, w))."""
        points = self.encoder(rgb)
        return points, self.decode(points)

    @staticmethod
    def reconstruction_target(rgb: Tensor, recon_size: tuple[int, int]) -> Tensor:
        """Grayscale, area-downsampled RGB (B, 3, H, W) in [0, 1] -> (B, 1, h, w); recon_size is (width, height)."""
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"expected RGB images (B, 3, H, W), got {tuple(rgb.shape)}")
        luma = torch.tensor(_LUMA, dtype=rgb.dtype, device=rgb.device).view(1, 3, 1, 1)
        gray = (rgb * luma).sum(dim=1, keepdim=True)
        return F.interpolate(gray, size=(recon_size[1], recon_size[0]), mode="area")

    @staticmethod
    def downsample_mask(mask: Tensor, recon_size: tuple[int, int]) -> Tensor:
        """Object mask (B, H, W) bool -> fraction of object pixels (B, 1, h, w) in [0, 1] at recon_size (w, h)."""
        if mask.ndim != 3:
            raise ValueError(f"expected masks (B, H, W), got {tuple(mask.shape)}")
        return F.interpolate(mask[:, None].float(), size=(recon_size[1], recon_size[0]), mode="area")


def autoencoder_loss(
    reconstruction: Tensor,
    target: Tensor,
    mask: Tensor | None = None,
    mask_weight: float = 10.0,
    group: RankGroup | None = None,
) -> Tensor:
    """Mean squared reconstruction error; with a mask (B, 1, h, w) in [0, 1], object pixels weigh mask_weight x more.

    The masked loss is a weighted mean, sum(w * e) / sum(w) with w = 1 + (mask_weight - 1) * mask, so it stays on the
    scale of the plain MSE (and equals it for an empty mask) whatever fraction of the image the object covers.
    Over the ranks of `group` (each with an equal share of the batch) it is this rank's term of the batch's loss.
    """
    if reconstruction.shape != target.shape:
        raise ValueError(f"reconstruction {tuple(reconstruction.shape)} and target {tuple(target.shape)} differ")
    err = (reconstruction - target).pow(2)
    if mask is None:
        return err.mean()
    if mask.shape != err.shape:
        raise ValueError(f"mask {tuple(mask.shape)} must match the reconstruction {tuple(err.shape)}")
    weight = 1 + (mask_weight - 1) * mask.to(err.dtype)
    return weighted_mean((weight * err).sum(), weight.sum(), group)


def pretrain_autoencoder(
    images: np.ndarray,
    masks: np.ndarray | None,
    steps: int,
    batch_size: int = 16,
    lr: float = 1e-3,
    seed: int = 0,
    feature_points: int = 16,
    recon_size: tuple[int, int] = (40, 30),
    on_step: Callable[[int, float], None] | None = None,
    channels: tuple[int, ...] = (64, 32),
    device: str | torch.device = "cpu",
    group: RankGroup | None = None,
) -> SpatialAutoencoder:
    """Train a SpatialAutoencoder on images (N, H, W, 3) uint8 with Adam; returns it in eval mode.

    masks (N, H, W) bool switch on the masked reconstruction loss; channels are the encoder's hidden conv widths.
    Batches are drawn with replacement from a generator seeded with `seed`, which also seeds the initial weights (the
    global RNG is left untouched), so a fixed seed gives the same weights on CPU. The model trains on `device` (its
    forward pass under that device's autocast, the loss in float32); the images stay on the CPU and each batch is
    copied there. on_step(step, loss) is called after every step, step counting from 0. Over the ranks of `group`
    every rank draws the whole batch and trains on its share of it under DDP (the same steps as one process).
    """
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"expected images (N, H, W, 3) uint8, got {images.shape} {images.dtype}")
    if len(images) == 0:
        raise ValueError("no images to pretrain on")
    if masks is not None and masks.shape != images.shape[:3]:
        raise ValueError(f"masks {masks.shape} must be (N, H, W) = {images.shape[:3]}")
    if steps < 0 or batch_size < 1:
        raise ValueError(f"steps must be >= 0 and batch_size >= 1, got {steps} and {batch_size}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = SpatialAutoencoder(feature_points, recon_size, channels)
    device = torch.device(device)
    model = prepare_module(model, device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    generator = torch.Generator().manual_seed(seed)
    images_t = torch.from_numpy(np.ascontiguousarray(images))  # (N, H, W, 3) uint8, stays on the CPU
    masks_t = None if masks is None else torch.from_numpy(np.ascontiguousarray(masks, dtype=bool))
    share = group.ranks.share(batch_size) if group is not None else range(batch_size)
    with split_over_ranks(model, group) as stepper:
        for step in range(steps):
            idx = torch.randint(len(images_t), (batch_size,), generator=generator)[share.start : share.stop]
            rgb = to_device(images_t[idx], device).permute(0, 3, 1, 2).float() / 255.0  # (B, 3, H, W)
            target = SpatialAutoencoder.reconstruction_target(rgb, model.recon_size)
            mask = (
                None
                if masks_t is None
                else SpatialAutoencoder.downsample_mask(to_device(masks_t[idx], device), model.recon_size)
            )
            with autocast(device):
                _, reconstruction = stepper(rgb)
            loss = autoencoder_loss(reconstruction.float(), target, mask, group=group)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if on_step is not None:
                on_step(step, rank_mean(float(loss.detach()), group))
    return model.eval()
