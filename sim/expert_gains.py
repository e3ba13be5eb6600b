"""How sharply an expert's setpoint answers the state it sees: the gain a cloned policy has to reproduce.

A policy regresses the expert's action from its observation. Where the expert's setpoint moves by centimetres
when the object moves by a millimetre (a lift that completes over 3 mm of plate travel, a push line whose direction
turns with every millimetre near the goal), a regression error of a millimetre in the input becomes centimetres
in the output. The gain is measured on the states the expert visits: each is moved by a small Gaussian step
(the object in x and y, or the hand in x, y and z) and the setpoint the expert then asks for, after the clamps every
command goes through, is compared with the one it asked for before. Gain 1: the setpoint moves as far as the state
did (a setpoint fixed to the object, or to the hand); 0: it does not move.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace

import numpy as np
from pydrake.math import RigidTransform

from sim.commands import clamp_setpoint, setpoint_from_action
from sim.experts import Controller
from sim.scenario import ControllerConfig
from sim.simulation import Observation

STEP_M = 5e-4  # the state's move per axis (standard deviation): about what a cloned policy's input error is


@dataclass(frozen=True)
class Visit:
    """A state the expert acted on, and the expert as it was just before (its internal state included)."""

    expert: Controller
    obs: Observation


@dataclass
class VisitRecorder:
    """Wraps an expert and keeps every `every`-th state it acts on (a Controller itself)."""

    expert: Controller
    every: int = 5
    visits: list[Visit] = field(default_factory=list)
    _step: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"every must be at least 1, got {self.every}")

    @property
    def done(self) -> bool:
        return self.expert.done

    @property
    def uses_images(self) -> bool:
        return self.expert.uses_images

    def reset(self) -> None:
        self.expert.reset()
        self._step = 0

    def select_action(self, obs: Observation) -> np.ndarray:
        if self._step % self.every == 0:
            self.visits.append(Visit(copy.deepcopy(self.expert), obs))
        self._step += 1
        return self.expert.select_action(obs)


@dataclass(frozen=True)
class SetpointGains:
    """Gains over the visited states: median, 90th percentile and the share above 2, for object and hand moves."""

    states: int
    step_m: float
    object_median: float
    object_p90: float
    object_share_over_2: float
    hand_median: float
    hand_p90: float
    hand_share_over_2: float


def _setpoint(visit: Visit, obs: Observation, limits: ControllerConfig) -> np.ndarray:
    """The clamped setpoint's position a copy of the visit's expert asks for in `obs`."""
    expert = copy.deepcopy(visit.expert)
    X_cmd, width = setpoint_from_action(obs.X_WE, expert.select_action(obs))
    return np.asarray(clamp_setpoint(obs.X_WE, X_cmd, width, limits).X_WE_cmd.translation(), float)


def _moved(X: RigidTransform, delta: np.ndarray) -> RigidTransform:
    return RigidTransform(X.rotation(), X.translation() + delta)


def visit_gains(
    visit: Visit, limits: ControllerConfig, rng: np.random.Generator, step_m: float = STEP_M, samples: int = 4
) -> tuple[float, float]:
    """(object gain, hand gain) at one state: the setpoint's RMS move over the state's RMS move."""
    base = _setpoint(visit, visit.obs, limits)
    gains = []
    for axes, move in ((2, "object"), (3, "hand")):
        moves, answers = [], []
        for _ in range(samples):
            delta = np.zeros(3)
            delta[:axes] = rng.normal(0.0, step_m, axes)
            if move == "object":
                obs = replace(visit.obs, X_WO=_moved(visit.obs.object_pose(), delta))
            else:
                obs = replace(visit.obs, X_WE=_moved(visit.obs.X_WE, delta))
            moves.append(float(delta @ delta))
            answers.append(float(np.sum((_setpoint(visit, obs, limits) - base) ** 2)))
        gains.append(float(np.sqrt(np.mean(answers) / np.mean(moves))))
    return gains[0], gains[1]


def setpoint_gains(
    visits: list[Visit], limits: ControllerConfig, seed: int = 0, step_m: float = STEP_M, samples: int = 4
) -> SetpointGains:
    """The gains of `visits` (at least one)."""
    if not visits:
        raise ValueError("no visited states to measure the expert's gain on")
    rng = np.random.default_rng(seed)
    measured = np.array([visit_gains(v, limits, rng, step_m, samples) for v in visits])
    obj, hand = measured[:, 0], measured[:, 1]
    return SetpointGains(
        states=len(visits),
        step_m=step_m,
        object_median=float(np.median(obj)),
        object_p90=float(np.quantile(obj, 0.9)),
        object_share_over_2=float(np.mean(obj > 2.0)),
        hand_median=float(np.median(hand)),
        hand_p90=float(np.quantile(hand, 0.9)),
        hand_share_over_2=float(np.mean(hand > 2.0)),
    )
