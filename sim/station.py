"""One builder for the world: a `Scenario` in, a named Drake `Diagram` with named exported ports out.

Inputs:  `X_WE_cmd` (RigidTransform, the end-effector setpoint), `gripper_width_cmd` (1, metres),
         `object_wrench_W` (6, a force/torque [tau; f] on the object's centre of mass in world frame: disturbances).
Outputs: `iiwa_state` (14), `wsg_state` (4), `object_state` (13: quaternion wxyz, p, w, v), `body_poses`,
         `query_object`, and per camera `<name>_rgb` (rgba8), `<name>_depth_mm` (uint16), `<name>_label`.

The arm and gripper are position-controlled by the plant's PD actuators (gains in the SDFormat files) with
gravity disabled on them, standing in for the iiwa's and WSG's own joint controllers. A differential IK
integrator turns the setpoint into joint position commands within the joint speed limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import Value
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    RenderCameraCore,
    RenderEngineVtkParams,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import (
    DifferentialInverseKinematicsIntegrator,
    DifferentialInverseKinematicsParameters,
)
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    ExternallyAppliedSpatialForce,
    ExternallyAppliedSpatialForce_,
    MultibodyPlant,
    MultibodyPlantConfig,
)
from pydrake.multibody.tree import Body, Frame, ModelInstanceIndex
from pydrake.systems.framework import BasicVector, Context, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import StateInterpolatorWithDiscreteDerivative
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from sim.models import model_path
from sim.scenario import CameraConfig, Scenario

IIWA_JOINTS = 7
RENDERER = "vtk"


def look_at(eye_W: tuple[float, float, float], target_W: tuple[float, float, float]) -> RigidTransform:
    """Camera pose X_WC for a camera at `eye_W` looking at `target_W` (Drake camera: +z forward, +y down)."""
    eye = np.asarray(eye_W, float)
    z = np.asarray(target_W, float) - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight down: pick any right vector
        x = np.array([0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), eye)


def intrinsics(camera: CameraConfig) -> np.ndarray:
    """The 3x3 intrinsics K of `camera`: pixel (u, v) integer at the pixel's centre, principal point centred."""
    f = camera.focal
    return np.array([[f, 0.0, camera.width / 2.0 - 0.5], [0.0, f, camera.height / 2.0 - 0.5], [0.0, 0.0, 1.0]])


def camera_info(camera: CameraConfig) -> CameraInfo:
    """Drake's camera model for `camera`.

    Drake's renderer samples pixel (u, v) along the ray through (u + 0.5, v + 0.5) of its CameraInfo, so the
    principal point handed to Drake is half a pixel right and down of the one in K (measured: the table plane
    back-projects 2 mm too high at 160 x 120 without this).
    """
    f = camera.focal
    return CameraInfo(camera.width, camera.height, f, f, camera.width / 2.0, camera.height / 2.0)


@dataclass(frozen=True)
class CameraSpec:
    """What is known exactly about a camera: its intrinsics and pose."""

    name: str
    K: np.ndarray  # (3, 3)
    X_WC: np.ndarray  # (4, 4)
    width: int
    height: int


@dataclass
class Station:
    """The built diagram and the handles a simulation needs."""

    scenario: Scenario
    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: SceneGraph
    controller_plant: MultibodyPlant
    iiwa: ModelInstanceIndex
    wsg: ModelInstanceIndex
    object: ModelInstanceIndex
    object_body: Body
    ee_frame: Frame
    ik: DifferentialInverseKinematicsIntegrator
    iiwa_command: StateInterpolatorWithDiscreteDerivative
    cameras: list[CameraSpec]
    label_object: int
    label_robot: tuple[int, ...]
    board: ModelInstanceIndex | None = None  # the calibration board on the hand, when the scenario asks for it

    def q0(self) -> np.ndarray:
        """The arm's home configuration in radians."""
        return np.deg2rad(np.asarray(self.scenario.q0_deg, float))


class GripperCommand(LeafSystem):
    """Width command (1) -> desired state of the two finger joints [q_left, q_right, v_left, v_right].

    In wsg50.sdf each finger's joint position is its distance from the centre plane: width = q_left + q_right.
    """

    def __init__(self) -> None:
        super().__init__()
        self.DeclareVectorInputPort("width", 1)
        # Computed again only when the input changes: by default an output depends on time and state too, and
        # this Python callback would run at every physics step (a third of the simulation's time).
        self.DeclareVectorOutputPort(
            "desired_state", 4, self.CalcDesiredState, prerequisites_of_calc={self.all_input_ports_ticket()}
        )

    def CalcDesiredState(self, context: Context, output: BasicVector) -> None:
        half = float(np.clip(self.get_input_port(0).Eval(context)[0], 0.0, 0.11)) / 2.0
        output.SetFromVector(np.array([half, half, 0.0, 0.0]))


class ObjectWrench(LeafSystem):
    """A wrench [tau; f] in world frame at the object's centre of mass -> the plant's applied spatial forces."""

    def __init__(self, body: Body) -> None:
        super().__init__()
        self._body_index = body.index()
        self.DeclareVectorInputPort("wrench_W", 6)
        self.DeclareAbstractOutputPort(
            "spatial_forces",
            lambda: Value[list[ExternallyAppliedSpatialForce_[float]]](),
            self.CalcForces,
            prerequisites_of_calc={self.all_input_ports_ticket()},  # not at every physics step (GripperCommand)
        )

    def CalcForces(self, context: Context, output: object) -> None:
        wrench = self.get_input_port(0).Eval(context)
        force = ExternallyAppliedSpatialForce()
        force.body_index = self._body_index
        force.p_BoBq_B = np.zeros(3)
        force.F_Bq_W = SpatialForce(tau=wrench[:3], f=wrench[3:])
        output.set_value([force])  # type: ignore[attr-defined]


def _add_plant(
    builder: DiagramBuilder, scenario: Scenario
) -> tuple[MultibodyPlant, SceneGraph, ModelInstanceIndex, ModelInstanceIndex, ModelInstanceIndex, Body]:
    """The plant with the arm, the gripper on its flange, the table and the task's object:
    (plant, scene graph, iiwa, wsg, object model, object body)."""
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=scenario.physics_step_s, discrete_contact_approximation="sap"), builder
    )
    plant.set_name("plant")
    parser = Parser(plant)
    parser.SetAutoRenaming(True)
    (iiwa,) = parser.AddModels(str(model_path("iiwa14")))
    (wsg,) = parser.AddModels(str(model_path("wsg50")))
    parser.AddModels(str(model_path("table")))  # static: no weld needed
    (obj,) = parser.AddModels(str(model_path(scenario.task.object)))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("iiwa_link_0", iiwa))
    plant.WeldFrames(plant.GetFrameByName("iiwa_link_7_flange", iiwa), plant.GetFrameByName("body", wsg))
    for robot in (iiwa, wsg):
        plant.set_gravity_enabled(robot, False)
    if scenario.calibration_board:
        _add_calibration_board(plant, parser, wsg)
    plant.Finalize()
    object_body = plant.GetBodyByName(_first_body_name(plant, obj), obj)
    return plant, scene_graph, iiwa, wsg, obj, object_body


def _add_calibration_board(plant: MultibodyPlant, parser: Parser, wsg: ModelInstanceIndex) -> ModelInstanceIndex:
    """The ChArUco board welded to the gripper's body below the finger tips (sim/calibration/board.py)."""
    from sim.calibration.board import X_GB

    (board,) = parser.AddModels(str(model_path("charuco_board")))
    plant.WeldFrames(plant.GetFrameByName("body", wsg), plant.GetFrameByName("board", board), X_GB)
    plant.set_gravity_enabled(board, False)  # held by the gripper's controller, which has no gravity either
    return board


def _controller_plant(
    plant: MultibodyPlant, iiwa: ModelInstanceIndex, wsg: ModelInstanceIndex
) -> tuple[MultibodyPlant, Frame]:
    """The controller's model: the arm alone, with the end-effector frame E where the gripper's grasp frame is."""
    controller_plant = MultibodyPlant(0.0)
    (ctrl_iiwa,) = Parser(controller_plant).AddModels(str(model_path("iiwa14")))
    controller_plant.WeldFrames(controller_plant.world_frame(), controller_plant.GetFrameByName("iiwa_link_0"))
    X_7E = _grasp_in_link7(plant, iiwa, wsg)
    ee_frame = controller_plant.AddFrame(
        _fixed_frame("E", controller_plant.GetFrameByName("iiwa_link_7", ctrl_iiwa), X_7E)
    )
    controller_plant.Finalize()
    return controller_plant, ee_frame


def differential_ik(
    scenario: Scenario, controller_plant: MultibodyPlant, ee_frame: Frame
) -> DifferentialInverseKinematicsIntegrator:
    """The differential IK integrator every hand setpoint goes through, in the simulation and on the real arm: joint
    speeds at the controller's fraction of the iiwa's limits, inside its joint limits, centred on the home pose."""
    control = scenario.controller
    params = DifferentialInverseKinematicsParameters(IIWA_JOINTS, IIWA_JOINTS)
    v_max = controller_plant.GetVelocityUpperLimits() * control.joint_speed_fraction
    params.set_joint_velocity_limits((-v_max, v_max))
    params.set_joint_position_limits(
        (controller_plant.GetPositionLowerLimits(), controller_plant.GetPositionUpperLimits())
    )
    params.set_nominal_joint_position(np.deg2rad(np.asarray(scenario.q0_deg, float)))
    params.set_joint_centering_gain(0.02 * np.eye(IIWA_JOINTS))
    return DifferentialInverseKinematicsIntegrator(
        controller_plant, ee_frame, 1.0 / control.ik_rate_hz, params, log_only_when_result_state_changes=True
    )


def _add_arm_control(
    builder: DiagramBuilder,
    scenario: Scenario,
    controller_plant: MultibodyPlant,
    ee_frame: Frame,
    plant: MultibodyPlant,
    iiwa: ModelInstanceIndex,
) -> tuple[DifferentialInverseKinematicsIntegrator, StateInterpolatorWithDiscreteDerivative]:
    """Differential IK from the exported `X_WE_cmd` to the arm's desired state: (ik, its state interpolator)."""
    ik = differential_ik(scenario, controller_plant, ee_frame)
    ik_dt = 1.0 / scenario.controller.ik_rate_hz
    builder.AddNamedSystem("diff_ik", ik)
    to_state = StateInterpolatorWithDiscreteDerivative(IIWA_JOINTS, ik_dt, suppress_initial_transient=True)
    builder.AddNamedSystem("iiwa_command", to_state)
    builder.Connect(ik.get_output_port(), to_state.get_input_port())
    builder.Connect(to_state.get_output_port(), plant.get_desired_state_input_port(iiwa))
    builder.ExportInput(ik.GetInputPort("X_AE_desired"), "X_WE_cmd")
    return ik, to_state


def build_station(scenario: Scenario) -> Station:
    """Build the station diagram for `scenario`."""
    builder = DiagramBuilder()
    plant, scene_graph, iiwa, wsg, obj, object_body = _add_plant(builder, scenario)
    controller_plant, ee_frame = _controller_plant(plant, iiwa, wsg)
    ik, to_state = _add_arm_control(builder, scenario, controller_plant, ee_frame, plant, iiwa)

    gripper = builder.AddNamedSystem("wsg_command", GripperCommand())
    builder.Connect(gripper.get_output_port(), plant.get_desired_state_input_port(wsg))
    builder.ExportInput(gripper.get_input_port(), "gripper_width_cmd")

    wrench = builder.AddNamedSystem("object_wrench", ObjectWrench(object_body))
    builder.Connect(wrench.get_output_port(), plant.get_applied_spatial_force_input_port())
    builder.ExportInput(wrench.get_input_port(), "object_wrench_W")

    builder.ExportOutput(plant.get_state_output_port(iiwa), "iiwa_state")
    builder.ExportOutput(plant.get_state_output_port(wsg), "wsg_state")
    builder.ExportOutput(plant.get_state_output_port(obj), "object_state")
    builder.ExportOutput(plant.get_body_poses_output_port(), "body_poses")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")

    cameras: list[CameraSpec] = []
    if scenario.render and scenario.cameras:
        scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(RenderEngineVtkParams()))
        for cam in scenario.cameras:
            cameras.append(_add_camera(builder, scene_graph, cam))

    diagram = builder.Build()
    diagram.set_name("station")
    robot_labels = tuple(int(b) for m in (iiwa, wsg) for b in plant.GetBodyIndices(m))
    board = plant.GetModelInstanceByName("charuco_board") if scenario.calibration_board else None
    return Station(
        scenario=scenario,
        diagram=diagram,
        plant=plant,
        scene_graph=scene_graph,
        controller_plant=controller_plant,
        iiwa=iiwa,
        wsg=wsg,
        object=obj,
        object_body=object_body,
        ee_frame=ee_frame,
        ik=ik,
        iiwa_command=to_state,
        cameras=cameras,
        label_object=int(object_body.index()),
        label_robot=robot_labels,
        board=board,
    )


def camera_spec(cam: CameraConfig) -> CameraSpec:
    """Intrinsics and pose of a configured camera (known exactly, whether or not it renders here)."""
    return CameraSpec(cam.name, intrinsics(cam), look_at(cam.eye_W, cam.target_W).GetAsMatrix4(), cam.width, cam.height)


def _add_camera(builder: DiagramBuilder, scene_graph: SceneGraph, cam: CameraConfig) -> CameraSpec:
    X_WC = look_at(cam.eye_W, cam.target_W)
    near, far = cam.depth_range_m
    core = RenderCameraCore(RENDERER, camera_info(cam), ClippingRange(0.05, far + 1.0), RigidTransform())
    sensor = RgbdSensor(
        scene_graph.world_frame_id(),
        X_WC,
        ColorRenderCamera(core, False),
        DepthRenderCamera(core, DepthRange(near, far)),
    )
    builder.AddNamedSystem(f"camera_{cam.name}", sensor)
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    builder.ExportOutput(sensor.color_image_output_port(), f"{cam.name}_rgb")
    builder.ExportOutput(sensor.depth_image_16U_output_port(), f"{cam.name}_depth_mm")
    builder.ExportOutput(sensor.label_image_output_port(), f"{cam.name}_label")
    return CameraSpec(cam.name, intrinsics(cam), X_WC.GetAsMatrix4(), cam.width, cam.height)


def _fixed_frame(name: str, parent: Frame, X_PF: RigidTransform) -> Frame:
    from pydrake.multibody.tree import FixedOffsetFrame

    return FixedOffsetFrame(name, parent, X_PF)


def _grasp_in_link7(plant: MultibodyPlant, iiwa: ModelInstanceIndex, wsg: ModelInstanceIndex) -> RigidTransform:
    context = plant.CreateDefaultContext()
    link7 = plant.GetFrameByName("iiwa_link_7", iiwa)
    grasp = plant.GetFrameByName("grasp", wsg)
    return plant.CalcRelativeTransform(context, link7, grasp)


def _first_body_name(plant: MultibodyPlant, model: ModelInstanceIndex) -> str:
    return str(plant.get_body(plant.GetBodyIndices(model)[0]).name())
