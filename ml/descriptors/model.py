"""A trained descriptor network as a file: weights, resolved config, normalization and descriptor statistics.

Loading refuses files without the config or the normalization constants (no silent fallbacks). The weights are
saved as CPU tensors and loaded onto the device asked for, so a model trained on a GPU loads on any machine.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ml.descriptors.config import DescriptorTrainingConfig
from ml.descriptors.network import DenseDescriptorNet, DescriptorNetConfig
from ml.device import cpu_state, module_device, prepare_module
from sim.atomic_io import atomic_open

FORMAT = "vmc-descriptor-model"
FORMAT_VERSION = 1
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class DescriptorModelError(ValueError):
    """A descriptor model file that cannot be used."""


@dataclass
class DescriptorModel:
    """A descriptor network ready to describe images, with what it was trained with."""

    net: DenseDescriptorNet
    config: DescriptorTrainingConfig
    stats: dict[str, list[float]] = field(default_factory=dict)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the images the network was trained on."""
        return self.config.size

    @torch.no_grad()
    def describe(self, rgb: torch.Tensor) -> torch.Tensor:
        """Descriptor image (D, H, W), on the CPU, of one (3, H, W) image in [0, 1] (run where the network is)."""
        return self.net(rgb[None].to(module_device(self.net)))[0].cpu()


def save_descriptor_model(model: DescriptorModel, path: Path) -> Path:
    """Write the model atomically; returns `path`."""
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": model.config.model_dump(mode="json"),
        "network": model.config.network().model_dump(mode="json"),
        "normalization": {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD)},
        "descriptor_stats": model.stats,
        "initialized_from": model.net.initialized_from,
        "state_dict": cpu_state(model.net.state_dict()),
    }
    with atomic_open(path, "wb") as f:
        torch.save(payload, f)
    return path


def load_descriptor_model(path: Path, device: str | torch.device = "cpu") -> DescriptorModel:
    """Load a model written by `save_descriptor_model` onto `device`; clear errors for anything else."""
    if not path.is_file():
        raise DescriptorModelError(f"no descriptor model at {path}")
    try:
        payload: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise DescriptorModelError(f"{path} is not a readable descriptor model: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise DescriptorModelError(f"{path} is not a descriptor model (format {payload.get('format')!r})")
    for key in ("config", "network", "normalization", "state_dict"):
        if key not in payload:
            raise DescriptorModelError(f"{path} lacks {key!r}; retrain or re-export it")
    network = DescriptorNetConfig.model_validate({**payload["network"], "pretrained": "none"})
    net = DenseDescriptorNet(network)
    net.load_state_dict(payload["state_dict"])
    net.initialized_from = str(payload.get("initialized_from", "unknown"))
    net.eval()
    config = DescriptorTrainingConfig.model_validate(payload["config"])
    net = prepare_module(net, torch.device(device))
    return DescriptorModel(net=net, config=config, stats=payload.get("descriptor_stats", {}))
