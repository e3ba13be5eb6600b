"""The optimization loop descriptor and policy training share: steps, resume, checkpoints, metrics, stopping.

A run is stepped from its first step or from a checkpoint's; `hooks.check` may stop it between steps (saving
the state it is handed first), `hooks.save_state` keeps a checkpoint every `checkpoint_every` steps, and every
step's metrics go to `hooks.on_metrics`. A checkpoint holds the step, the modules, the optimizer, the learning-rate
schedule and the random streams, so a resumed run takes the same steps as one that was never stopped. Its tensors
are CPU copies whatever device the run is on, so a run checkpointed on a GPU resumes on any machine (`restore` loads
them into the modules and the optimizer where those are).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from ml.device import cpu_state


def _noop_metrics(step: int, metrics: dict[str, float]) -> None:
    del step, metrics


def _noop_state(step: int, state: dict[str, Any]) -> None:
    del step, state


def _noop_check(checkpoint: Callable[[], dict[str, Any]]) -> None:
    del checkpoint


@dataclass
class TrainingHooks:
    """How a training run reports and is stopped (the job context, or a progress bar)."""

    on_metrics: Callable[[int, dict[str, float]], None] = _noop_metrics
    save_state: Callable[[int, dict[str, Any]], None] = _noop_state
    check: Callable[[Callable[[], dict[str, Any]]], None] = _noop_check
    log: Callable[[str], None] = field(default=lambda _line: None)


@dataclass
class Optimization:
    """What one run optimizes and the random streams it draws from; its checkpoint state and how to restore it.

    `modules` are saved under their names; `generator` is a torch generator of the run's own (None: the run
    draws from torch's global stream, which is saved instead, as `torch_rng`); `extra` adds fields a run needs
    back on resume (a descriptor set, a normalization).
    """

    modules: Mapping[str, nn.Module]
    optimizer: torch.optim.Optimizer
    schedule: torch.optim.lr_scheduler.LRScheduler
    rng: np.random.Generator
    generator: torch.Generator | None = None
    extra: Callable[[], dict[str, Any]] = dict

    def state(self, step: int) -> dict[str, Any]:
        """The checkpoint of the run about to take `step` (CPU tensors)."""
        state: dict[str, Any] = {"step": step}
        state.update({name: module.state_dict() for name, module in self.modules.items()})
        state["optimizer"] = self.optimizer.state_dict()
        state["schedule"] = self.schedule.state_dict()
        state["rng"] = self.rng.bit_generator.state
        if self.generator is not None:
            state["generator"] = self.generator.get_state()
        else:
            state["torch_rng"] = torch.get_rng_state()
        state.update(self.extra())
        return cpu_state(state)

    def restore(self, resume: dict[str, Any] | None) -> int:
        """Load a checkpoint's state (None: start fresh); the step to go on from."""
        if resume is None:
            return 0
        for name, module in self.modules.items():
            module.load_state_dict(resume[name])
        self.optimizer.load_state_dict(resume["optimizer"])
        self.schedule.load_state_dict(resume["schedule"])
        self.rng.bit_generator.state = resume["rng"]
        if self.generator is not None:
            self.generator.set_state(resume["generator"])
        else:
            torch.set_rng_state(resume["torch_rng"])
        return int(resume["step"])


def run_steps(
    optimization: Optimization,
    start: int,
    steps: int,
    step: Callable[[int], dict[str, float]],
    hooks: TrainingHooks,
    checkpoint_every: int,
) -> None:
    """Take steps `start` .. `steps - 1`; `step(i)` does one update and returns its metrics."""
    for i in range(start, steps):
        hooks.check(lambda i=i: optimization.state(i))
        hooks.on_metrics(i, step(i))
        if (i + 1) % checkpoint_every == 0 and i + 1 < steps:
            hooks.save_state(i + 1, optimization.state(i + 1))
