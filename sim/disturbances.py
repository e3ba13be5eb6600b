"""Random pushes on the object: the push tasks get them while recording and while evaluating."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.tasks import Disturbances


@dataclass(frozen=True)
class Push:
    """A horizontal force on the object's centre of mass, held from `start_s` for `duration_s`."""

    start_s: float
    duration_s: float
    force_W: np.ndarray  # (3,)

    def wrench_W(self) -> np.ndarray:
        """The push as a wrench [tau; f]."""
        return np.concatenate([np.zeros(3), self.force_W])


class Disturber:
    """Decides, step by step and reproducibly from its seed, when and how hard to push."""

    def __init__(self, config: Disturbances, seed: int) -> None:
        self.config = config
        self.rng = np.random.default_rng([seed, 11])
        self.pushes: list[Push] = []

    def maybe_push(self, time_s: float, dt: float) -> Push | None:
        """A push starting in [time_s, time_s + dt), or None; logged in `pushes`."""
        c = self.config
        if not c.enabled or c.max_force_n <= 0 or c.probability_per_s <= 0:
            return None
        if self.rng.random() < 1.0 - np.exp(-c.probability_per_s * dt):
            angle = self.rng.uniform(0.0, 2.0 * np.pi)
            magnitude = self.rng.uniform(0.5, 1.0) * c.max_force_n
            force = magnitude * np.array([np.cos(angle), np.sin(angle), 0.0])
            push = Push(time_s, min(c.duration_s, dt), force)
            self.pushes.append(push)
            return push
        return None
