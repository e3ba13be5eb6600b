"""The simulated station as a calibration rig: the board on the hand, the arm posed by IK, cameras rendered.

The arm is put at each pose directly (joint positions from an IK solve, no dynamics): the views are what a real arm
gives once it has settled at a pose. The measured hand pose is the plant's, as the real arm's is computed from its
measured joints. Only the camera asked for is rendered.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.solvers import Solve

from sim.calibration.session import CameraToCalibrate
from sim.objects import object_rest_height_m
from sim.scenario import Scenario
from sim.station import build_station, camera_spec

IK_POSITION_TOLERANCE_M = 1e-4
IK_ANGLE_TOLERANCE_RAD = 1e-3


class SimCalibrationRig:
    """A `CalibrationRig` on the Drake station of `scenario` (its cameras, arm and workspace)."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario.model_copy(update={"calibration_board": True, "render": True, "render_labels": False})
        self.station = build_station(self.scenario)
        st, plant = self.station, self.station.plant
        self.context = st.diagram.CreateDefaultContext()
        self._plant_context = plant.GetMyMutableContextFromRoot(self.context)
        self._q = st.q0()
        plant.SetPositions(self._plant_context, st.iiwa, self._q)
        half = self.scenario.initial_gripper_width_m / 2.0
        plant.SetPositions(self._plant_context, st.wsg, np.array([half, half]))
        nx, ny, _ = self.scenario.object_nominal_W
        rest = RigidTransform(np.array([nx, ny, object_rest_height_m(self.scenario.task.object)]))
        plant.SetFreeBodyPose(self._plant_context, st.object_body, rest)
        control = self.scenario.controller
        self.workspace_W = (np.asarray(control.workspace_min_W, float), np.asarray(control.workspace_max_W, float))
        self._ik_context = st.controller_plant.CreateDefaultContext()

    def cameras(self) -> list[CameraToCalibrate]:
        """Every camera of the scenario, distortion-free, its configured pose as the guess."""
        specs = [camera_spec(c) for c in self.scenario.cameras]
        return [CameraToCalibrate(s.name, s.K, np.zeros(5), (s.width, s.height), s.X_WC) for s in specs]

    def true_X_WC(self, camera: str) -> np.ndarray:
        """Where the simulated camera really is."""
        (spec,) = [camera_spec(c) for c in self.scenario.cameras if c.name == camera]
        return spec.X_WC

    def hand_pose(self) -> np.ndarray:
        """The plant's hand pose X_WE (the gripper's grasp frame)."""
        plant = self.station.plant
        grasp = plant.GetFrameByName("grasp", self.station.wsg)
        return np.asarray(plant.CalcRelativeTransform(self._plant_context, plant.world_frame(), grasp).GetAsMatrix4())

    def true_X_EB(self) -> np.ndarray:
        """Where the board really is in the hand."""
        plant = self.station.plant
        grasp = plant.GetFrameByName("grasp", self.station.wsg)
        board = plant.GetFrameByName("board", self.station.board)
        return np.asarray(plant.CalcRelativeTransform(self._plant_context, grasp, board).GetAsMatrix4())

    def joints_for(self, X_WE: np.ndarray) -> np.ndarray | None:
        """Arm joints nearest the current ones that put the hand at X_WE, within the joint limits; None if none."""
        plant, frame = self.station.controller_plant, self.station.ee_frame
        X = RigidTransform(X_WE)
        ik = InverseKinematics(plant, self._ik_context)
        p = X.translation()
        world = plant.world_frame()
        tol = IK_POSITION_TOLERANCE_M
        ik.AddPositionConstraint(frame, np.zeros(3), world, p - tol, p + tol)
        ik.AddOrientationConstraint(world, X.rotation(), frame, RotationMatrix(), IK_ANGLE_TOLERANCE_RAD)
        q = ik.q()
        ik.prog().AddQuadraticErrorCost(np.eye(len(self._q)), self._q, q)
        ik.prog().SetInitialGuess(q, self._q)
        result = Solve(ik.prog())
        return np.asarray(result.GetSolution(q), float) if result.is_success() else None

    def move_hand(self, X_WE: np.ndarray) -> np.ndarray | None:
        """Put the arm where the hand is at X_WE; the measured hand pose, None when the arm cannot reach it."""
        q = self.joints_for(X_WE)
        if q is None:
            return None
        self._q = q
        self.station.plant.SetPositions(self._plant_context, self.station.iiwa, q)
        return self.hand_pose()

    def capture(self, camera: str) -> np.ndarray:
        """Render `camera`'s colour image now.  # (H, W, 3) uint8"""
        rgba = cast(Any, self.station.diagram.GetOutputPort(f"{camera}_rgb").Eval(self.context)).data
        return np.array(rgba[:, :, :3], dtype=np.uint8)
