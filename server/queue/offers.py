"""What a worker offers and what a job needs: `gpu` (a CUDA device for training) and `render` (the simulator's cameras,
for demonstrations and rollouts).

A job's needs are stored on its row as one canonical text (`"gpu,render"`, `""` for none), so that a claim can pick
the jobs a worker can run with an `IN` over the subsets of its offers (`within`) on SQLite and PostgreSQL alike.
A worker's offers are declared (`vmc worker --offers gpu,render`, `VMC_WORKER_OFFERS`) or, left unset, what the
machine has (`detect`): `render` always (Drake renders headless on the CPU), `gpu` when torch sees a CUDA device.
"""

from __future__ import annotations

from collections.abc import Iterable
from itertools import combinations
from pathlib import Path

OFFERS = ("gpu", "render")
# Device files a CUDA (or ROCm) GPU leaves on a machine: without any of them torch cannot see one, and a worker need
# not spend seconds importing torch to find that out.
GPU_DEVICE_FILES = (Path("/dev/nvidiactl"), Path("/proc/driver/nvidia"), Path("/dev/kfd"), Path("/dev/dxg"))


def parse(value: str | Iterable[str]) -> tuple[str, ...]:
    """Offers or needs from `"gpu,render"` or a list, sorted and without repeats; a ValueError names a wrong one."""
    items = value.split(",") if isinstance(value, str) else list(value)
    names = {str(item).strip().lower() for item in items if str(item).strip()}
    unknown = sorted(names - set(OFFERS))
    if unknown:
        raise ValueError(f"unknown offer(s) {', '.join(map(repr, unknown))}: a worker offers {' and '.join(OFFERS)}")
    return tuple(sorted(names))


def text(names: Iterable[str]) -> str:
    """The canonical text of a set of offers or needs, as the `jobs.needs` column stores it."""
    return ",".join(parse(names))


def within(offers: Iterable[str]) -> list[str]:
    """The canonical texts of every set of needs that `offers` covers (the empty set included)."""
    mine = parse(offers)
    return [",".join(c) for n in range(len(mine) + 1) for c in combinations(mine, n)]


def covers(offers: Iterable[str], needs: Iterable[str]) -> bool:
    """Whether a worker offering `offers` can run a job that needs `needs`."""
    return set(parse(needs)) <= set(parse(offers))


def may_have_gpu() -> bool:
    """Whether a GPU's device files are here (a cheap test before torch's)."""
    return any(path.exists() for path in GPU_DEVICE_FILES)


def detect() -> tuple[str, ...]:
    """What this machine offers: `render`, and `gpu` when torch sees a CUDA device."""
    if not may_have_gpu():
        return ("render",)
    import torch

    return parse(["render", *(["gpu"] if torch.cuda.is_available() else [])])


def describe_device(offers: Iterable[str], device: str = "auto") -> str:
    """Where a worker's networks run by default (`device`: VMC_DEVICE), for the workers page: "cuda:0 (NVIDIA H100
    80GB HBM3)", "cpu (AMD EPYC 7B13)"; a `gpu` offer on a machine with no GPU says so."""
    from ml.device import DeviceUnavailableError, cpu_name

    declared_gpu = "gpu" in parse(offers)
    if not may_have_gpu():
        where = f"cpu ({cpu_name()})"
        return f"{where}; gpu declared, but this machine has no GPU device" if declared_gpu else where
    from ml.device import device_name, resolve

    try:
        chosen = resolve(device)
    except DeviceUnavailableError as exc:
        return f"cpu ({cpu_name()}); {exc}"
    return f"{chosen} ({device_name(chosen)})"
