"""The dense descriptor network: shapes at both output strides, ImageNet weights only from the local cache."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import pytest
import torch
import torchvision
from pydantic import ValidationError

from ml.descriptors.network import DenseDescriptorNet, DescriptorNetConfig, imagenet_weights_path, inference_net

H, W = 96, 128
Backbone = Literal["resnet34", "resnet18"]
Stride8 = Literal["dilated", "skip"]


@pytest.fixture(autouse=True)
def private_hub(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """An empty torch hub cache for each test, and any attempt to download fails the test."""
    hub = tmp_path / "hub"
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(hub))

    def no_download(*args: object, **kwargs: object) -> None:
        raise AssertionError("the descriptor network must never download weights")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", no_download)
    monkeypatch.setattr(torchvision.models._api, "load_state_dict_from_url", no_download)
    return hub


@pytest.mark.parametrize(
    ("backbone", "stride", "size", "stride8"),
    [
        ("resnet34", 8, (H, W), "dilated"),
        ("resnet34", 8, (H, W), "skip"),
        ("resnet34", 32, (H, W), "dilated"),
        ("resnet18", 8, (48, 64), "dilated"),
        ("resnet18", 8, (48, 64), "skip"),
        ("resnet18", 4, (48, 64), "skip"),
        ("resnet18", 32, (64, 96), "dilated"),
    ],
)
def test_output_shapes(backbone: Backbone, stride: Literal[4, 8, 32], size: tuple[int, int], stride8: Stride8) -> None:
    config = DescriptorNetConfig(backbone=backbone, output_stride=stride, descriptor_dim=5, stride8=stride8)
    net = DenseDescriptorNet(config).eval()
    h, w = size
    image = torch.rand(1, 3, h, w)
    with torch.no_grad():
        coarse = net.forward_coarse(image)
        des = net(image)
    assert coarse.shape == (1, 5, h // stride, w // stride)
    assert des.shape == (1, 5, h, w)
    assert torch.allclose(des, net.upsample(coarse, (h, w)))
    assert net.initialized_from == "random"


@pytest.mark.parametrize("stride8", ["dilated", "skip"])
def test_stride_8_keeps_odd_sizes_close(stride8: Stride8) -> None:
    net = DenseDescriptorNet(DescriptorNetConfig(backbone="resnet18", stride8=stride8)).eval()
    with torch.no_grad():
        coarse = net.forward_coarse(torch.rand(1, 3, 60, 84))
        des = net(torch.rand(1, 3, 60, 84))
    assert coarse.shape[-2:] == (8, 11)  # ceil(60 / 8), ceil(84 / 8)
    assert des.shape[-2:] == (60, 84)


@pytest.mark.parametrize(("stride", "stride8"), [(8, "dilated"), (8, "skip"), (4, "skip")])
def test_gradients_reach_every_stage(stride: Literal[4, 8], stride8: Stride8) -> None:
    config = DescriptorNetConfig(backbone="resnet18", descriptor_dim=3, output_stride=stride, stride8=stride8)
    net = DenseDescriptorNet(config)
    image = torch.rand(1, 3, 48, 48, requires_grad=True)
    des = net(image)
    (des[:, :, 10:20, 30:40] ** 2).sum().backward()
    weights = [net.stem[0].weight, net.layer1[0].conv1.weight, net.layer3[0].conv1.weight, net.layer4[1].conv2.weight]
    if net.skip is not None:
        skip = net.skip
        weights += [skip.lateral(level).weight for level in ((1, 2, 3, 4) if stride == 4 else (2, 3, 4))]
        weights.append(skip.smooth.weight)
    for weight in [*weights, net.head.weight]:
        assert isinstance(weight, torch.Tensor) and weight.grad is not None and weight.grad.abs().sum() > 0
    assert image.grad is not None and torch.isfinite(image.grad).all()


def test_normalized_descriptors_have_unit_length() -> None:
    net = DenseDescriptorNet(DescriptorNetConfig(backbone="resnet18", output_stride=32, normalize=True)).eval()
    with torch.no_grad():
        des = net(torch.rand(1, 3, 64, 64))
    assert torch.allclose(des.norm(dim=1), torch.ones(1, 64, 64), atol=1e-5)


def test_auto_without_cache_is_random_and_imagenet_explains_where_the_file_goes(private_hub: Path) -> None:
    assert DenseDescriptorNet(DescriptorNetConfig(backbone="resnet18")).initialized_from == "random"
    with pytest.raises(FileNotFoundError, match=r"resnet18-f37072fd\.pth") as info:
        DenseDescriptorNet(DescriptorNetConfig(backbone="resnet18", pretrained="imagenet"))
    assert str(private_hub / "checkpoints") in str(info.value)


def test_cached_imagenet_file_is_loaded(private_hub: Path) -> None:
    path = imagenet_weights_path("resnet18")
    assert path == private_hub / "checkpoints" / "resnet18-f37072fd.pth"
    path.parent.mkdir(parents=True)
    reference = torchvision.models.resnet18(weights=None)
    torch.save(reference.state_dict(), path)
    for mode in ("auto", "imagenet"):
        net = DenseDescriptorNet(DescriptorNetConfig(backbone="resnet18", pretrained=mode))
        assert net.initialized_from == "imagenet" and net.weights_path == path
        assert torch.equal(net.layer3[0].conv1.weight, reference.layer3[0].conv1.weight)
        assert torch.equal(net.state_dict()["stem.1.running_var"], reference.bn1.running_var)
    assert DenseDescriptorNet(DescriptorNetConfig(backbone="resnet18", pretrained="none")).initialized_from == "random"


def test_unreadable_cached_file_is_an_error(private_hub: Path) -> None:
    path = imagenet_weights_path("resnet18")
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(RuntimeError, match="could not load ImageNet weights"):
        DenseDescriptorNet(DescriptorNetConfig(backbone="resnet18", pretrained="auto"))


def test_config_rejects_unknown_fields_and_bad_values() -> None:
    with pytest.raises(ValidationError):
        DescriptorNetConfig.model_validate({"descriptor_dims": 3})
    with pytest.raises(ValidationError):
        DescriptorNetConfig.model_validate({"output_stride": 16})
    with pytest.raises(ValidationError):
        DescriptorNetConfig(descriptor_dim=0)
    with pytest.raises(ValidationError, match="stride8 to 'skip'"):
        DescriptorNetConfig(output_stride=4, stride8="dilated")


def test_rejects_non_rgb_input() -> None:
    net = DenseDescriptorNet(DescriptorNetConfig(backbone="resnet18", output_stride=32))
    with pytest.raises(ValueError, match="B, 3, H, W"):
        net(torch.rand(3, 32, 32))
    with pytest.raises(TypeError, match="float RGB"):
        net(torch.zeros(1, 3, 32, 32, dtype=torch.uint8))


def test_dilated_stages_keep_the_pretrained_parameter_shapes() -> None:
    dilated = DenseDescriptorNet(DescriptorNetConfig(backbone="resnet18", output_stride=8))
    conv = dilated.layer4[1].conv1
    assert isinstance(conv, torch.nn.Conv2d) and conv.dilation == (4, 4) and conv.stride == (1, 1)
    plain = torchvision.models.resnet18(weights=None)
    ours = [tuple(t.shape) for name, t in dilated.state_dict().items() if not name.startswith("head.")]
    theirs = [tuple(t.shape) for name, t in plain.state_dict().items() if not name.startswith("fc.")]
    assert ours == theirs


def test_skip_connections_keep_the_strided_backbone() -> None:
    net = DenseDescriptorNet(DescriptorNetConfig(backbone="resnet18", stride8="skip"))
    conv = net.layer4[0].conv1
    assert isinstance(conv, torch.nn.Conv2d) and conv.stride == (2, 2) and conv.dilation == (1, 1)
    plain = torchvision.models.resnet18(weights=None)
    ours = [tuple(t.shape) for name, t in net.state_dict().items() if not name.startswith(("head.", "skip."))]
    theirs = [tuple(t.shape) for name, t in plain.state_dict().items() if not name.startswith("fc.")]
    assert ours == theirs  # ImageNet weights still fit


@pytest.mark.parametrize(
    ("backbone", "stride", "stride8"),
    [("resnet34", 8, "dilated"), ("resnet18", 8, "dilated"), ("resnet18", 8, "skip"), ("resnet18", 4, "skip")],
)
def test_inference_copy_gives_the_same_descriptors_and_leaves_the_original_trainable(
    backbone: Backbone, stride: Literal[4, 8], stride8: Stride8
) -> None:
    torch.manual_seed(0)
    config = DescriptorNetConfig(backbone=backbone, descriptor_dim=3, output_stride=stride, stride8=stride8)
    net = DenseDescriptorNet(config)
    for module in net.modules():  # BatchNorm statistics unlike the identity, as after training
        if isinstance(module, torch.nn.BatchNorm2d):
            assert module.running_mean is not None and module.running_var is not None
            module.running_mean.uniform_(-0.2, 0.2)
            module.running_var.uniform_(0.5, 1.5)
            module.weight.data.uniform_(0.5, 1.5)
    net.eval()
    fast = inference_net(net)
    image = torch.rand(2, 3, H, W)
    with torch.no_grad():
        expected, got = net(image), fast(image)
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=1e-3, atol=1e-3 * float(expected.abs().max()))
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules()) > 0
    assert all(p.requires_grad for p in net.parameters())
