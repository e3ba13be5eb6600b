"""What teleoperation and recording drive: the simulated station (`StationSim`) or the real one over LCM
(`sim.lcm.station.LcmStation`), behind one interface.

Both hold a built station (`station`, and `context` with the robot's measured state in its plant, for drawing), the
controller's clamps and rate, and the latest setpoint. Only a simulation places the object (`reset`) and pushes it
(`set_object_wrench`); `simulated` says which one it is. Only the real one faults (`fault`, cleared by `rearm`).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context

from sim.scenario import Scenario
from sim.simulation import Observation
from sim.station import CameraSpec, Station
from sim.task_runtime import ObjectConfig


class SimulationOnlyError(RuntimeError):
    """Something only a simulation can do (place or push the object) was asked of the real robot."""


class Robot(Protocol):
    scenario: Scenario
    station: Station
    context: Context
    cameras: list[CameraSpec]
    control_dt: float
    X_WE_cmd: RigidTransform
    width_cmd: float
    simulated: bool

    @property
    def fault(self) -> str | None:
        """Why the robot is not being commanded (the real one: a stale status, a torque), until `rearm()`."""
        ...

    def reset(self, config: ObjectConfig) -> Observation: ...

    def hand_pose(self) -> RigidTransform: ...

    def gripper_width(self) -> float: ...

    def command_setpoint(self, X_WE_cmd: RigidTransform, width_m: float) -> bool: ...

    def apply_action(self, action: np.ndarray) -> bool:
        """A relative action (7) as the clamped setpoint; whether a clamp changed it."""
        ...

    def advance(self, duration_s: float | None = None) -> None: ...

    def observe(self, render: bool = True) -> Observation: ...

    def set_object_wrench(self, wrench_W: np.ndarray) -> None: ...

    def rearm(self) -> None: ...

    def close(self) -> None: ...
