"""The hand frame E of the station's arm model, for an arm known only by its joint angles (the real one): the
hand pose of a joint configuration, and the joints that put the hand at a pose (nearest to a seed)."""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.solvers import Solve

from sim.scenario import scenario_for_task
from sim.station import build_station

POSITION_TOLERANCE_M = 1e-4
ANGLE_TOLERANCE_RAD = 1e-3


class HandKinematics:
    """Forward and inverse kinematics of the station's controller model (the arm with its grasp frame E)."""

    def __init__(self) -> None:
        station = build_station(scenario_for_task("reach_t", render=False))  # the arm and E are the same for every task
        self.plant = station.controller_plant
        self.frame = station.ee_frame
        self._context = self.plant.CreateDefaultContext()

    def hand_pose(self, q: np.ndarray) -> RigidTransform:
        self.plant.SetPositions(self._context, np.asarray(q, float))
        return self.frame.CalcPoseInWorld(self._context)

    def joints_for(self, X_WE: RigidTransform, q_seed: np.ndarray) -> np.ndarray:
        """The joint angles nearest `q_seed` that put E at `X_WE`; ValueError when there are none."""
        ik = InverseKinematics(self.plant)
        p = X_WE.translation()
        world = self.plant.world_frame()
        ik.AddPositionConstraint(self.frame, np.zeros(3), world, p - POSITION_TOLERANCE_M, p + POSITION_TOLERANCE_M)
        ik.AddOrientationConstraint(world, X_WE.rotation(), self.frame, RotationMatrix(), ANGLE_TOLERANCE_RAD)
        q = ik.q()
        seed = np.asarray(q_seed, float)
        ik.prog().AddQuadraticErrorCost(np.eye(len(seed)), seed, q)
        ik.prog().SetInitialGuess(q, seed)
        result = Solve(ik.prog())
        if not result.is_success():
            raise ValueError(f"no joint configuration puts the hand at {np.round(p, 4).tolist()}")
        return np.asarray(result.GetSolution(q), float)
