"""A fixed workload timed beside a benchmark, so that figures from different days can be put side by side.

This machine's speed drifts over a day by up to ~1.8x (shared host); the same run's reference says which kind of
moment a figure was measured in.
"""

from __future__ import annotations

import statistics
import time

import torch


def reference_ms(repeats: int = 15) -> float:
    """Median milliseconds of one 1024 x 1024 float32 matrix product (torch's threads)."""
    generator = torch.Generator().manual_seed(0)
    a = torch.rand(1024, 1024, generator=generator)
    b = torch.rand(1024, 1024, generator=generator)
    torch.mm(a, b)  # warm-up
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - started)
    return round(1000 * statistics.median(times), 2)


def source_commit() -> str:
    """The short commit of the checkout this code runs from ("unknown" outside a git checkout)."""
    import subprocess
    from pathlib import Path

    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"
