"""The one device a run's networks use, and what running on it means.

A device is spelled `auto` (CUDA when torch sees a GPU, else the CPU), `cpu`, `cuda` or `cuda:N`: `VMC_DEVICE`
(`server.settings`), or a job config's `device` field, which overrides it. `resolve` turns the spelling into a
`torch.device` and refuses one this machine does not have, naming it. On CUDA a run trains its image networks under
bfloat16 autocast where the GPU supports it (the losses are reduced in float32), with channels-last convolution
weights and cuDNN's autotuner, and copies batches through pinned host memory; on the CPU none of that applies, so the
same code runs in float32 and results differ between devices by float rounding only. Whatever the device, files are
written with CPU tensors (`cpu_state`), so a model trained on a GPU loads on a machine without one.

Configs and settings validate a spelling with `DeviceSpec` without importing torch; the functions import it.
"""

from __future__ import annotations

import platform
import re
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

from pydantic import AfterValidator, Field

if TYPE_CHECKING:
    import torch
    from torch import Tensor, nn

SPELLING = re.compile(r"^(auto|cpu|cuda|cuda:[0-9]{1,2})$")
SPELLINGS = "auto, cpu, cuda or cuda:N"
DESCRIPTION = (
    "Where the networks run: auto (CUDA when present, else the CPU), cpu, cuda or cuda:N; "
    "default: the VMC_DEVICE setting."
)
CPU_INFO = Path("/proc/cpuinfo")

ModuleT = TypeVar("ModuleT", bound="nn.Module")
StateT = TypeVar("StateT")


class DeviceUnavailableError(RuntimeError):
    """A device spelled right that this machine does not have (cuda without a GPU, cuda:7 with two)."""


def check_spelling(spec: str) -> str:
    """`spec` if it names a device (auto, cpu, cuda, cuda:N); a ValueError naming it otherwise."""
    if not SPELLING.fullmatch(spec):
        raise ValueError(f"device must be {SPELLINGS}; got {spec!r}")
    return spec


# A device as configs and settings spell it, checked when they are validated (not whether it is present).
DeviceSpec = Annotated[str, AfterValidator(check_spelling), Field(json_schema_extra={"pattern": SPELLING.pattern})]


def resolve(spec: str | torch.device | None = "auto") -> torch.device:
    """The torch.device `spec` names (None: auto); `DeviceUnavailableError` naming it when it is not here.

    auto is the first CUDA device when torch sees one, else the CPU; cuda is the current CUDA device (cuda:0).
    """
    import torch

    text = check_spelling(str(spec) if isinstance(spec, torch.device) else spec or "auto")
    if text == "auto":
        return resolve("cuda") if torch.cuda.is_available() else torch.device("cpu")
    if text == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise DeviceUnavailableError(
            f"device {text!r} is not available here: torch {torch.__version__} sees no CUDA GPU "
            f"(built for CUDA {torch.version.cuda or 'none'}); use cpu or auto"
        )
    index = int(text.partition(":")[2] or torch.cuda.current_device())
    count = torch.cuda.device_count()
    if index >= count:
        raise DeviceUnavailableError(
            f"device {text!r} is not available here: this machine has {count} CUDA GPU(s), cuda:0..cuda:{count - 1}"
        )
    return torch.device("cuda", index)


def device_name(device: torch.device) -> str:
    """What the device is, for records: the GPU's name ("NVIDIA H100 80GB HBM3"), or the CPU's model name."""
    import torch

    if device.type == "cuda":
        return str(torch.cuda.get_device_name(device))
    return cpu_name()


def cpu_name() -> str:
    """The processor's model name ("AMD EPYC 7B13"): /proc/cpuinfo's, else platform's, else the architecture."""
    try:
        for line in CPU_INFO.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "cpu"


def autocast(device: torch.device) -> AbstractContextManager[Any]:
    """Mixed precision for the forward pass of a network that trains on `device`: bfloat16 autocast on a CUDA GPU
    that supports it, nothing (float32) elsewhere. Cast what comes out to float32 before reducing a loss."""
    import torch

    if device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return nullcontext()


def full_precision(tensor: Tensor) -> AbstractContextManager[Any]:
    """A float32 region inside `autocast`, for `tensor`'s device: keypoint distances and softmaxes, whose errors
    bfloat16 would magnify. Cast what comes in from the network to float32 inside it."""
    import torch

    return torch.autocast(tensor.device.type, enabled=False)


def prepare_module(module: ModuleT, device: torch.device) -> ModuleT:
    """`module` moved to `device`; on CUDA with channels-last convolution weights (the layout cuDNN's fastest
    kernels take) and cuDNN's autotuner on (a run's batches keep their shapes)."""
    import torch

    if device.type != "cuda":
        return module.to(device)
    torch.backends.cudnn.benchmark = True
    return module.to(device, memory_format=torch.channels_last)


def module_device(module: nn.Module) -> torch.device:
    """The device `module`'s weights are on (the CPU for a module without any)."""
    import torch

    for tensor in (*module.parameters(), *module.buffers()):
        return tensor.device
    return torch.device("cpu")


def to_device(tensor: Tensor, device: torch.device) -> Tensor:
    """A host tensor on `device`: through pinned memory and an asynchronous copy on CUDA, as it is on the CPU."""
    if device.type != "cuda" or tensor.device.type != "cpu":
        return tensor.to(device)
    return tensor.pin_memory().to(device, non_blocking=True)


def cpu_state(state: StateT) -> StateT:
    """`state` (a state_dict, an optimizer's, a checkpoint: dicts, lists and tuples of tensors and plain values)
    with every tensor detached, contiguous and on the CPU (copied there from a GPU; a contiguous CPU tensor is kept
    as it is), so that a file written on a GPU loads on a machine without one."""
    copied: StateT = _on_cpu(state)
    return copied


def _on_cpu(value: Any) -> Any:
    import torch

    if isinstance(value, torch.Tensor):
        return value.detach().to("cpu").contiguous()
    if isinstance(value, dict):
        copied = type(value)((key, _on_cpu(item)) for key, item in value.items())
        if hasattr(value, "_metadata"):  # a state_dict's module versions, read by load_state_dict
            copied._metadata = value._metadata  # type: ignore[attr-defined]
        return copied
    if isinstance(value, tuple) and hasattr(value, "_fields"):  # a named tuple
        return type(value)(*(_on_cpu(item) for item in value))
    if isinstance(value, list | tuple):
        return type(value)(_on_cpu(item) for item in value)
    return value
