"""Dense descriptor network f_dense: RGB image -> D-dimensional descriptor image [PDC: Resnet34_8s].

A torchvision ResNet without its pooling and classifier, a 1x1 convolution to D channels, and bilinear upsampling
back to the input size. The stride-8 map comes one of two ways (`stride8`):

- "dilated" [PDC]: layer3 and layer4 are dilated so that they keep layer2's stride-8 resolution. layer4 then
  runs on 16 times the positions it was built for: most of the network's cost.
- "skip" (FCN / feature-pyramid style): layer3 and layer4 keep their strides (16, 32); their outputs are projected,
  upsampled and added to layer2's (stride 8), then smoothed by one 3x3 convolution. The same ResNet-18 at 320x240
  in about a quarter of the time. With an output stride of 4, layer1 (stride 4) joins the path too.

ImageNet weights are used only when torchvision's weight file is already in the local torch hub cache; nothing is
ever downloaded.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Literal
from urllib.parse import urlparse

import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import Tensor, nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from ml.descriptors.config import check_stride

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _torchvision_models() -> Any:
    """torchvision's models, imported when a network is built: importing torchvision costs seconds (it pulls in
    torch._dynamo), which processes that never build a descriptor network (ground-truth policies) need not pay."""
    import torchvision.models

    return torchvision.models


def _weights(backbone: str) -> Any:
    models = _torchvision_models()
    return {"resnet34": models.ResNet34_Weights.IMAGENET1K_V1, "resnet18": models.ResNet18_Weights.IMAGENET1K_V1}[
        backbone
    ]


def _builder(backbone: str) -> Any:
    models = _torchvision_models()
    return {"resnet34": models.resnet34, "resnet18": models.resnet18}[backbone]


class DescriptorNetConfig(BaseModel):
    """Architecture of the dense descriptor network; saved resolved beside every checkpoint."""

    model_config = ConfigDict(extra="forbid")

    backbone: Literal["resnet34", "resnet18"] = "resnet34"
    descriptor_dim: int = Field(default=3, ge=1, le=1024)
    # 4 needs stride8 "skip": layer1 joins the top-down path too.
    output_stride: Literal[4, 8, 32] = 8
    # How a stride-8 map is made (ignored at stride 32): dilated layer3/layer4 [PDC], or strided stages joined
    # by a top-down path with skip connections (cheaper; see the module docstring).
    stride8: Literal["dilated", "skip"] = "dilated"
    # "auto": ImageNet weights if torchvision's file is in the local hub cache, else random init.
    # "imagenet": the cached file is required. "none": random init.
    pretrained: Literal["auto", "imagenet", "none"] = "auto"
    # L2-normalize descriptors (PDC trains unnormalized descriptors).
    normalize: bool = False

    @model_validator(mode="after")
    def _check(self) -> DescriptorNetConfig:
        check_stride(self.output_stride, self.stride8)
        return self


def imagenet_weights_path(backbone: Literal["resnet34", "resnet18"]) -> Path:
    """Where torchvision's ImageNet weight file for `backbone` lives in the local torch hub cache."""
    filename = Path(urlparse(_weights(backbone).url).path).name
    return Path(torch.hub.get_dir()) / "checkpoints" / filename


def _dilate_layer(layer: nn.Sequential, dilation: int) -> None:
    """Turn a strided ResNet stage into a stride-1 stage with dilated 3x3 convolutions (DeepLab style).

    As torchvision does for Bottleneck nets, the first block's first conv keeps the previous stage's dilation
    (`dilation // 2`); every later 3x3 conv uses `dilation`. Padding equals dilation so sizes are preserved.
    """
    for index, block in enumerate(layer):
        for name, module in block.named_modules():
            if not isinstance(module, nn.Conv2d):
                continue
            if module.stride != (1, 1):
                module.stride = (1, 1)
            if module.kernel_size == (3, 3):
                d = dilation // 2 if (index == 0 and name == "conv1") else dilation
                module.dilation = (d, d)
                module.padding = (d, d)


def _out_channels(layer: nn.Sequential) -> int:
    """Channels a ResNet stage puts out (its last block's input width, for basic and bottleneck blocks alike)."""
    conv1 = layer[-1].conv1
    assert isinstance(conv1, nn.Conv2d)
    return conv1.in_channels


class SkipHead(nn.Module):
    """Top-down path: layer4 (stride 32) and layer3 (stride 16) projected, upsampled and added to layer2 (stride 8),
    and for an output stride of 4 on to layer1 as well.

    Each stage gets a 1x1 projection to `width` channels (`lateral1` .. `lateral4`); the sum is smoothed by a 3x3
    convolution with BatchNorm and ReLU (feature-pyramid style).
    """

    def __init__(self, in_channels: dict[int, int], width: int) -> None:
        """`in_channels`: the channels of each stage joined, by layer number (1 to 4; 2 to 4 at stride 8)."""
        super().__init__()
        self.levels = sorted(in_channels, reverse=True)  # coarsest first
        for level, channels in in_channels.items():
            self.add_module(f"lateral{level}", nn.Conv2d(channels, width, kernel_size=1))
        self.smooth = nn.Conv2d(width, width, kernel_size=3, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)

    def lateral(self, level: int) -> nn.Conv2d:
        """The 1x1 projection of stage `level`."""
        conv = getattr(self, f"lateral{level}")
        assert isinstance(conv, nn.Conv2d)
        return conv

    def forward(self, stages: dict[int, Tensor]) -> Tensor:
        """`stages`: each joined stage's output, by layer number."""
        coarsest, *finer = self.levels
        x = self.lateral(coarsest)(stages[coarsest])
        for level in finer:
            lateral = self.lateral(level)(stages[level])
            x = lateral + F.interpolate(x, size=lateral.shape[-2:], mode="bilinear", align_corners=False)
        return self.relu(self.bn(self.smooth(x)))


class DenseDescriptorNet(nn.Module):
    """Fully convolutional ResNet producing a descriptor image of the input's size.

    `forward(image)` takes (B, 3, H, W) RGB in [0, 1] (ImageNet normalization happens inside) and returns
    (B, D, H, W); `forward_coarse` returns the (B, D, ceil(H/s), ceil(W/s)) map before upsampling.
    """

    initialized_from: str  # "imagenet" or "random"
    channels_last = False  # inference_net's copies take channels-last input
    weights_path: Path | None  # the ImageNet file that was loaded, if any

    def __init__(self, config: DescriptorNetConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else DescriptorNetConfig()
        resnet = _builder(self.config.backbone)(weights=None)
        self.initialized_from, self.weights_path = self._maybe_load_imagenet(resnet)

        self.skip: SkipHead | None = None
        head_channels = resnet.fc.in_features
        if self.config.output_stride == 8 and self.config.stride8 == "dilated":
            _dilate_layer(resnet.layer3, dilation=2)
            _dilate_layer(resnet.layer4, dilation=4)
        elif self.config.output_stride in (4, 8):
            layers = {1: resnet.layer1, 2: resnet.layer2, 3: resnet.layer3, 4: resnet.layer4}
            joined = range(1 if self.config.output_stride == 4 else 2, 5)
            head_channels = _out_channels(resnet.layer2)
            self.skip = SkipHead({i: _out_channels(layers[i]) for i in joined}, width=head_channels)
        self.stem = nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool)
        self.layer1 = resnet.layer1
        self.layer2 = resnet.layer2
        self.layer3 = resnet.layer3
        self.layer4 = resnet.layer4
        self.head = nn.Conv2d(head_channels, self.config.descriptor_dim, kernel_size=1)

        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def descriptor_dim(self) -> int:
        return self.config.descriptor_dim

    @property
    def output_stride(self) -> int:
        return self.config.output_stride

    def _maybe_load_imagenet(self, resnet: nn.Module) -> tuple[str, Path | None]:
        mode = self.config.pretrained
        if mode == "none":
            return "random", None
        path = imagenet_weights_path(self.config.backbone)
        if not path.is_file():
            if mode == "imagenet":
                url = _weights(self.config.backbone).url
                raise FileNotFoundError(
                    f"pretrained='imagenet' needs the torchvision weight file {path.name} at {path} "
                    f"(downloads are never attempted). Copy it there from {url}, or use pretrained='auto'/'none'."
                )
            return "random", None
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            resnet.load_state_dict(state)
        except Exception as exc:  # a present but unusable file is an error, never a silent fallback
            raise RuntimeError(f"could not load ImageNet weights from {path}: {exc}") from exc
        return "imagenet", path

    def forward_coarse(self, image: Tensor) -> Tensor:
        """Descriptors at the network's output stride: (B, 3, H, W) in [0, 1] -> (B, D, H/s, W/s)."""
        if image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(f"expected an image batch (B, 3, H, W), got {tuple(image.shape)}")
        if not image.is_floating_point():
            raise TypeError(f"expected float RGB in [0, 1], got {image.dtype} (divide uint8 images by 255)")
        x = (image - self.mean) / self.std
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        c1 = self.layer1(self.stem(x))
        c2 = self.layer2(c1)
        c3 = self.layer3(c2)
        c4 = self.layer4(c3)
        des = self.head(c4 if self.skip is None else self.skip({1: c1, 2: c2, 3: c3, 4: c4})).contiguous()
        return F.normalize(des, dim=1) if self.config.normalize else des

    def upsample(self, coarse: Tensor, size: tuple[int, int]) -> Tensor:
        """Bilinear upsampling of a coarse descriptor map to `size` = (H, W) (align_corners=False)."""
        return upsample_descriptors(coarse, size, self.config.normalize)

    def forward(self, image: Tensor) -> Tensor:
        """Full-resolution descriptor image: (B, 3, H, W) in [0, 1] -> (B, D, H, W)."""
        h, w = image.shape[-2:]
        return self.upsample(self.forward_coarse(image), (int(h), int(w)))


def upsample_descriptors(coarse: Tensor, size: tuple[int, int], normalize: bool) -> Tensor:
    """Bilinear upsampling of (B, D, h, w) descriptors to `size` = (H, W) (align_corners=False), L2-normalized
    again for a network that normalizes."""
    des = F.interpolate(coarse, size=size, mode="bilinear", align_corners=False)
    return F.normalize(des, dim=1) if normalize else des


def _fuse_pairs(module: nn.Module, pairs: list[tuple[str, str]]) -> None:
    """Fold each eval-mode BatchNorm `bn` into the convolution `conv` before it; the BatchNorm becomes Identity."""
    for conv_name, bn_name in pairs:
        conv, bn = getattr(module, conv_name), getattr(module, bn_name)
        assert isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)
        setattr(module, conv_name, fuse_conv_bn_eval(conv, bn))
        setattr(module, bn_name, nn.Identity())


def inference_net(net: DenseDescriptorNet) -> DenseDescriptorNet:
    """A frozen copy of `net` for the control loop: BatchNorms folded into the convolutions, channels-last memory.

    The same outputs as `net.eval()` up to float rounding, with fewer passes over memory. The copy cannot be trained.
    """
    fused = copy.deepcopy(net).eval().requires_grad_(False)
    _fuse_pairs(fused.stem, [("0", "1")])
    for layer in (fused.layer1, fused.layer2, fused.layer3, fused.layer4):
        for block in layer:
            _fuse_pairs(block, [(f"conv{i}", f"bn{i}") for i in (1, 2, 3) if hasattr(block, f"bn{i}")])
            if block.downsample is not None:
                _fuse_pairs(block.downsample, [("0", "1")])
    if fused.skip is not None:
        _fuse_pairs(fused.skip, [("smooth", "bn")])
    fused.channels_last = True
    return fused.to(memory_format=torch.channels_last)
