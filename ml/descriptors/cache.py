"""Descriptor images of whole episodes, computed once per (descriptor model, images, resolution) and kept.

With a frozen descriptor network (fixed descriptor set or descriptor-set optimization) a policy step never needs
the ResNet: the descriptor images are computed here once and stored as .npy files beside the data, either the
network's stride-8 map (`coarse`), that map upsampled twice (`coarse_x2`, stride 4), or upsampled to the image
(`image`, float16 to halve the memory). They are computed in batches on the network's device (`ml.device`), in
float32 whatever the device, so a cache built on a GPU holds what the CPU would compute, to float rounding.
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from ml.descriptors.network import DenseDescriptorNet
from ml.device import module_device, to_device
from sim.atomic_io import atomic_write_bytes

BATCH = 16


class DescriptorMaps(Protocol):
    """What describing needs of a network: a `DenseDescriptorNet` or its int8 copy (`ml.descriptors.int8`)."""

    def forward_coarse(self, images: torch.Tensor) -> torch.Tensor: ...

    def upsample(self, coarse: torch.Tensor, size: tuple[int, int]) -> torch.Tensor: ...

    def __call__(self, images: torch.Tensor) -> torch.Tensor: ...


def describe(net: DescriptorMaps, images: torch.Tensor, resolution: str) -> torch.Tensor:
    """Descriptor images of (B, 3, H, W) images in [0, 1] at `resolution`: "coarse" (stride s), "coarse_x2"
    (the coarse map bilinearly upsampled to twice its size) or "image"."""
    if resolution == "coarse":
        return net.forward_coarse(images)
    if resolution == "coarse_x2":
        coarse = net.forward_coarse(images)
        return net.upsample(coarse, (2 * int(coarse.shape[-2]), 2 * int(coarse.shape[-1])))
    if resolution == "image":
        return net(images)
    raise ValueError(f"descriptor resolution must be 'coarse', 'coarse_x2' or 'image', got {resolution!r}")


@torch.no_grad()
def episode_descriptors(net: DenseDescriptorNet, rgb: np.ndarray, resolution: str = "coarse") -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, D, h, w) descriptor images (float32, float16 at image size), in batches of
    `BATCH` frames on the network's device."""
    net.eval()
    device = module_device(net)
    out = []
    dtype = np.float16 if resolution == "image" else np.float32
    for start in range(0, len(rgb), BATCH):
        uint8 = to_device(torch.from_numpy(rgb[start : start + BATCH]), device)  # copied as bytes, converted there
        images = uint8.permute(0, 3, 1, 2).float() / 255.0
        out.append(describe(net, images, resolution).cpu().numpy().astype(dtype))
    return np.concatenate(out)


def cached_descriptors(
    net: DenseDescriptorNet,
    model_sha256: str,
    episode: Path,
    camera: str,
    rgb: np.ndarray,
    cache_dir: Path | None,
    resolution: str = "coarse",
) -> np.ndarray:
    """`episode_descriptors`, read from / written to `cache_dir/<model hash>/<episode>-<camera>-<size>-<images>.npy`.

    The file is keyed by a digest of the images themselves: episodes of different recordings share names
    (`ep_00000.zarr` in every batch of demonstrations), and one must never be answered with another's descriptors."""
    if cache_dir is None:
        return episode_descriptors(net, rgb, resolution)
    images = hashlib.blake2b(np.ascontiguousarray(rgb).data, digest_size=8).hexdigest()
    name = f"{episode.name}-{camera}-{rgb.shape[2]}x{rgb.shape[1]}-{resolution}-{images}.npy"
    path = cache_dir / model_sha256[:16] / name
    if path.is_file():
        try:
            cached = np.load(path)
            if cached.shape[0] == len(rgb):
                return cached
        except (OSError, ValueError):
            pass  # unreadable: compute it again and replace it
    des = episode_descriptors(net, rgb, resolution)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.save(buffer, des)
    atomic_write_bytes(path, buffer.getvalue())
    return des
