"""Coarse descriptor images of whole episodes, computed once per (descriptor model, episode, camera) and kept.

With a frozen descriptor network (fixed descriptor set or descriptor-set optimization) a policy step never needs
the ResNet: the stride-8 descriptor images are computed here once and stored as .npy files beside the data.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch

from ml.descriptor_net import DenseDescriptorNet
from sim.atomic_io import atomic_write_bytes

BATCH = 16


@torch.no_grad()
def coarse_descriptors(net: DenseDescriptorNet, rgb: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, D, H/s, W/s) float32 stride-s descriptor images."""
    net.eval()
    out = []
    for start in range(0, len(rgb), BATCH):
        images = torch.from_numpy(rgb[start : start + BATCH]).permute(0, 3, 1, 2).float() / 255.0
        out.append(net.forward_coarse(images).cpu().numpy().astype(np.float32))
    return np.concatenate(out)


def cached_coarse_descriptors(
    net: DenseDescriptorNet, model_sha256: str, episode: Path, camera: str, rgb: np.ndarray, cache_dir: Path | None
) -> np.ndarray:
    """`coarse_descriptors`, read from / written to `cache_dir/<model hash>/<episode>-<camera>.npy`."""
    if cache_dir is None:
        return coarse_descriptors(net, rgb)
    path = cache_dir / model_sha256[:16] / f"{episode.name}-{camera}-{rgb.shape[2]}x{rgb.shape[1]}.npy"
    if path.is_file():
        try:
            cached = np.load(path)
            if cached.shape[0] == len(rgb):
                return cached
        except (OSError, ValueError):
            pass  # unreadable: compute it again and replace it
    des = coarse_descriptors(net, rgb)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.save(buffer, des)
    atomic_write_bytes(path, buffer.getvalue())
    return des
