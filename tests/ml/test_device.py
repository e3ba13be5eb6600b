"""One device setting for every network (ml/device.py): how a spelling resolves and is refused, what the device
changes on the CPU (nothing), and files written with CPU tensors, so that what a GPU trained loads without one."""

from __future__ import annotations

import io
from collections import namedtuple
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from torch import nn

from ml import device as devices
from ml.descriptors.config import DescriptorTrainingConfig
from ml.device import (
    DeviceUnavailableError,
    autocast,
    cpu_state,
    device_name,
    full_precision,
    module_device,
    prepare_module,
    resolve,
    to_device,
)
from ml.policies.config import PolicyTrainingConfig
from ml.training_loop import Optimization
from server.schemas.job_configs import EvaluateConfig
from server.settings import Settings
from tests.ml.conftest import record_blind_episode

CPU = torch.device("cpu")
no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="refusing cuda needs a machine without a GPU")


def _tensors(state: Any) -> list[torch.Tensor]:
    """Every tensor in a nest of dicts, lists and tuples."""
    if isinstance(state, torch.Tensor):
        return [state]
    if isinstance(state, dict):
        return [t for value in state.values() for t in _tensors(value)]
    if isinstance(state, list | tuple):
        return [t for value in state for t in _tensors(value)]
    return []


def test_auto_picks_cuda_when_present_else_the_cpu_and_cpu_is_the_cpu() -> None:
    expected = torch.device("cuda", torch.cuda.current_device()) if torch.cuda.is_available() else CPU
    assert resolve("auto") == resolve(None) == resolve() == expected
    assert resolve("cpu") == resolve(CPU) == CPU
    assert device_name(CPU) == devices.cpu_name() != ""


@no_gpu
@pytest.mark.parametrize("spec", ["cuda", "cuda:0", "cuda:7"])
def test_a_cuda_device_this_machine_lacks_is_refused_naming_it(spec: str) -> None:
    with pytest.raises(DeviceUnavailableError, match=f"device '{spec}' is not available here"):
        resolve(spec)


@pytest.mark.parametrize("spec", ["tpu", "CUDA", "cuda:", "cuda:x", "gpu", ""])
def test_a_misspelt_device_is_a_validation_error_naming_it(spec: str) -> None:
    with pytest.raises(ValueError, match="device must be auto, cpu, cuda or cuda:N"):
        resolve(spec or "-")
    for model in (PolicyTrainingConfig, DescriptorTrainingConfig, EvaluateConfig):
        with pytest.raises(ValidationError, match=rf"device\n.*got '{spec}'"):
            model(device=spec)
    with pytest.raises(ValidationError, match=f"got '{spec}'"):
        Settings(device=spec)
    assert PolicyTrainingConfig(device="cuda:1").device == "cuda:1"  # spelt right: checked when a run starts
    assert PolicyTrainingConfig().device is None and Settings().device == "auto"


def test_the_cpus_name_comes_from_cpuinfo_else_from_the_platform(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\n")
    monkeypatch.setattr(devices, "CPU_INFO", info)
    assert devices.cpu_name() == "Test CPU 9000"
    monkeypatch.setattr(devices, "CPU_INFO", tmp_path / "missing")
    assert devices.cpu_name() != ""


def test_on_the_cpu_autocast_and_the_layout_change_nothing() -> None:
    conv = nn.Conv2d(3, 4, 3)
    assert prepare_module(conv, CPU) is conv and conv.weight.is_contiguous()
    assert module_device(conv) == CPU and module_device(nn.ReLU()) == CPU
    x = torch.rand(2, 3, 8, 8)
    assert to_device(x, CPU) is x
    with autocast(CPU):
        assert not torch.is_autocast_enabled("cpu")
        y = conv(x)
        with full_precision(y):
            z = y.float().softmax(-1)
    assert y.dtype == z.dtype == torch.float32
    with torch.autocast("cpu", dtype=torch.bfloat16):  # where autocast is on, full_precision turns it off
        assert conv(x).dtype == torch.bfloat16
        with full_precision(x):
            assert conv(x).dtype == torch.float32


def test_cpu_state_copies_every_tensor_to_the_cpu_and_keeps_the_rest() -> None:
    Pair = namedtuple("Pair", ["a", "b"])
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4))
    state: dict[str, Any] = {
        "net": net.state_dict(),
        "step": 3,
        "pairs": [Pair(torch.ones(2, requires_grad=True), "x")],
    }
    state["nchw"] = torch.rand(1, 3, 4, 4).contiguous(memory_format=torch.channels_last)
    copied = cpu_state(state)
    assert copied["step"] == 3 and copied["pairs"][0].b == "x" and isinstance(copied["pairs"][0], Pair)
    assert all(t.device == CPU and t.is_contiguous() and not t.requires_grad for t in _tensors(copied))
    assert copied["net"]._metadata == state["net"]._metadata  # module versions, which load_state_dict reads
    nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4)).load_state_dict(copied["net"])


def test_a_short_autoencoder_training_on_the_cpu_device_path_and_its_checkpoint_load_anywhere() -> None:
    from ml.policies.spatial_softmax import pretrain_autoencoder

    images = np.random.default_rng(0).integers(0, 255, (6, 24, 32, 3), dtype=np.uint8)
    losses: list[float] = []
    model = pretrain_autoencoder(
        images, images[..., 0] > 128, 3, batch_size=2, feature_points=3, recon_size=(8, 6), channels=(4, 4),
        on_step=lambda _step, loss: losses.append(loss), device=CPU,
    )  # fmt: skip
    assert len(losses) == 3 and all(np.isfinite(losses))
    assert all(p.device == CPU and p.dtype == torch.float32 for p in model.parameters())
    rgb = torch.from_numpy(images[:2]).permute(0, 3, 1, 2).float() / 255.0
    with torch.no_grad():
        points, reconstruction = model(rgb)
    assert points.shape == (2, 6) and points.dtype == torch.float32 and reconstruction.shape == (2, 1, 6, 8)

    optimizer = torch.optim.Adam(model.parameters())
    model(rgb)[1].sum().backward()
    optimizer.step()  # the optimizer has state to save
    with torch.no_grad():
        points = model(rgb)[0]
    schedule = torch.optim.lr_scheduler.StepLR(optimizer, 10)
    state = Optimization({"model": model}, optimizer, schedule, np.random.default_rng(0)).state(1)
    assert all(t.device == CPU for t in _tensors(state))  # what lets a checkpoint written on a GPU load here
    buffer = io.BytesIO()
    torch.save(state, buffer)
    for where in ("cpu", CPU):
        buffer.seek(0)
        loaded = torch.load(buffer, map_location=where, weights_only=True)
        again = type(model)(3, (8, 6), (4, 4))
        again.load_state_dict(loaded["model"])
        with torch.no_grad():
            torch.testing.assert_close(again.eval()(rgb)[0], points)


def test_policy_and_descriptor_files_hold_cpu_tensors_and_load_onto_a_device(tmp_path: Path) -> None:
    from ml.descriptors.model import DescriptorModel, load_descriptor_model, save_descriptor_model
    from ml.descriptors.network import DenseDescriptorNet
    from ml.policies.runtime import load_policy, load_policy_model
    from ml.policies.training import train_policy

    blind = record_blind_episode(tmp_path / "blind.zarr", time_limit_s=0.5)
    config = PolicyTrainingConfig(representation="gt_3d", steps=3, batch_size=4, device="cpu")
    result = train_policy(config, [blind], [], tmp_path / "gt", device=CPU)
    path = Path(str(result["model_path"]))
    payload = torch.load(path, map_location="cpu", weights_only=True)
    assert all(t.device == CPU for t in _tensors([payload["net"], payload["representation"]]))
    model = load_policy_model(path, CPU)
    assert module_device(model.net) == CPU and model.config.device == "cpu"
    assert load_policy(path, "cpu").device == CPU

    cfg = DescriptorTrainingConfig(image_size=(32, 24), backbone="resnet18", pretrained="none", descriptor_dim=3)
    saved = save_descriptor_model(DescriptorModel(DenseDescriptorNet(cfg.network()).eval(), cfg), tmp_path / "d.pt")
    state = torch.load(saved, map_location="cpu", weights_only=True)["state_dict"]
    assert state and all(t.device == CPU for t in state.values())
    described = load_descriptor_model(saved, CPU).describe(torch.rand(3, 24, 32))
    assert described.shape == (3, 24, 32) and described.device == CPU and described.dtype == torch.float32
