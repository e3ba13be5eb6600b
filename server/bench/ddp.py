"""Data-parallel descriptor training throughput: steps per second of the same run (the cpu preset, a global batch of
`batch` pairs) over 1 and 2 processes under torchrun: gloo on the CPU, where the machine's cores are shared among
the processes (OMP_NUM_THREADS = cores / processes), NCCL on GPUs, one per process (2 processes need 2 GPUs).

Timed from rank 0's metrics events after `warmup` steps, so start-up, loading and the final save are left out.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
from pathlib import Path
from typing import Any

import torch

from server.settings import Settings

WARMUP_STEPS = 2
PROCESSES = (1, 2)


def _step_times(events: Path, warmup: int) -> list[float]:
    """Seconds between consecutive steps' metrics after the first `warmup` steps."""
    times = [e["time"] for e in map(json.loads, events.read_text().splitlines()) if "metrics" in e]
    return [b - a for a, b in zip(times[warmup:], times[warmup + 1 :], strict=False)]


def _run(paths: list[Path], root: Path, processes: int, steps: int, batch: int, device: torch.device) -> dict[str, Any]:
    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.descriptors.distributed import RunFolder, train_descriptors_on_ranks
    from ml.launch import Launch

    config = DescriptorTrainingConfig(
        preset="cpu", steps=steps + WARMUP_STEPS + 1, batch_size=batch, pretrained="none", checkpoint_every=10**6
    )
    folder = root / f"processes_{processes}"
    env_threads = os.environ.get("OMP_NUM_THREADS")
    train_descriptors_on_ranks(
        config, paths, [], folder / "out", root, folder / "ranks", device_type=device.type, launch=Launch(processes)
    )
    gaps = _step_times(RunFolder(folder / "ranks").events, WARMUP_STEPS)
    step_s = statistics.median(gaps)
    return {
        "processes": processes,
        "threads_each": int(env_threads or max(1, (os.cpu_count() or 1) // processes)),
        "steps_timed": len(gaps),
        "steps_per_second": round(1.0 / step_s, 3),
        "pairs_per_second": round(batch / step_s, 3),
    }


def bench_ddp(steps: int = 10, batch: int = 2, device: str = "auto") -> dict[str, Any]:
    """Descriptor training steps per second with 1 and 2 processes on `device`'s kind; a fresh temporary data
    folder with four demonstrations at 320 x 240."""
    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.device import device_name, resolve
    from server.bench.descriptors import _episodes

    run_on = resolve(device)
    gpus = torch.cuda.device_count() if run_on.type == "cuda" else 0
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="vmc-bench-ddp-") as tmp:
        root = Path(tmp)
        settings = Settings(data_dir=root / "data", database_url=f"sqlite:///{root / 'bench.db'}", device=str(run_on))
        paths = [p for _, p in _episodes(settings, 4, (320, 240))]
        for processes in PROCESSES:
            if run_on.type == "cuda" and processes > gpus:
                runs.append({"processes": processes, "skipped": f"needs {processes} GPUs; this machine has {gpus}"})
                continue
            runs.append(_run(paths, settings.data_dir, processes, steps, batch, run_on))
    cfg = DescriptorTrainingConfig(preset="cpu").resolve()
    timed = {r["processes"]: r["steps_per_second"] for r in runs if "steps_per_second" in r}
    return {
        "bench": "ddp",
        "command": f"vmc bench ddp --steps {steps} --device {device}",
        "device": str(run_on),
        "device_name": device_name(run_on),
        "backend": "nccl" if run_on.type == "cuda" else "gloo",
        "cores": os.cpu_count(),
        "network": f"{cfg.backbone} stride {cfg.output_stride} ({cfg.stride8}), D={cfg.descriptor_dim}",
        "image_size": list(cfg.size),
        "crop_size": list(cfg.crop_size or cfg.size),
        "global_batch": batch,
        "runs": runs,
        "speedup": round(timed[2] / timed[1], 3) if len(timed) == 2 else None,
    }
