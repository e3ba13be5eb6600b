"""The project's robot and object models in a real Drake MultibodyPlant: kinematics, limits, PD actuation,
resting and pushing contact, textured rendering (RenderEngineVtk, headless)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from pydrake.geometry import (
    Box,
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    Mesh,
    RenderCameraCore,
    RenderEngineVtkParams,
    Role,
    SceneGraph,
)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import LoadModelDirectivesFromString, Parser, ProcessModelDirectives
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    ModelInstanceIndex,
    PdControllerGains,
    PrismaticJoint,
    RevoluteJoint,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, Context, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from sim.models import MODELS_DIR, add_package, available_models, model_path, package_url
from sim.models.make_textures import SUGAR_BOX_SIZE, box_obj, mtl, sugar_box_layout

FLANGE_HEIGHT_M = 0.36 + 0.42 + 0.40 + 0.126
GRASP_IN_FLANGE_M = 0.113
ARM_POSITION_LIMITS_DEG = (170, 120, 170, 120, 170, 120, 175)
ARM_VELOCITY_LIMITS_DEG = (85, 85, 100, 75, 130, 135, 135)
ARM_EFFORT_LIMITS = (320, 320, 176, 176, 110, 40, 40)


def _vec(values: Sequence[float]) -> Any:
    # pydrake's stubs type vectors as an ndarray no real array matches; Any keeps mypy out of it.
    return np.asarray(values, dtype=float)


def _pose(p: Sequence[float], rpy: Sequence[float] = (0.0, 0.0, 0.0)) -> RigidTransform:
    return RigidTransform(RollPitchYaw(*rpy), _vec(p))


def _builder() -> tuple[DiagramBuilder, MultibodyPlant, SceneGraph]:
    builder = DiagramBuilder()
    config = MultibodyPlantConfig(time_step=0.001, discrete_contact_approximation="sap")
    plant, scene_graph = AddMultibodyPlant(config, builder)
    return builder, plant, scene_graph


def _add(plant: MultibodyPlant, name: str) -> ModelInstanceIndex:
    (instance,) = Parser(plant).AddModels(model_path(name))
    return instance


def _add_robot(plant: MultibodyPlant) -> tuple[ModelInstanceIndex, ModelInstanceIndex]:
    """iiwa welded to the world at the origin, WSG welded to its flange."""
    iiwa, wsg = _add(plant, "iiwa14"), _add(plant, "wsg50")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("iiwa_link_0", iiwa))
    plant.WeldFrames(plant.GetFrameByName("iiwa_link_7_flange", iiwa), plant.GetFrameByName("body", wsg))
    return iiwa, wsg


def test_model_path_names_the_available_models() -> None:
    assert model_path("iiwa14") == MODELS_DIR / "iiwa14.sdf"
    assert {"iiwa14", "wsg50", "table", "sugar_box", "plate"} <= set(available_models())
    with pytest.raises(FileNotFoundError, match=r"available models: .*iiwa14"):
        model_path("iiwa7")


@pytest.mark.parametrize("name", ["iiwa14", "wsg50", "table", "sugar_box", "plate"])
def test_every_model_parses_into_a_plant(name: str) -> None:
    _, plant, _ = _builder()
    instance = _add(plant, name)
    plant.Finalize()
    assert plant.GetModelInstanceName(instance) == name
    assert plant.num_bodies() > 1


def test_models_load_through_directives_by_package_url() -> None:
    directives = f"""
directives:
- add_model: {{name: iiwa, file: "{package_url("iiwa14")}"}}
- add_weld: {{parent: world, child: iiwa::iiwa_link_0}}
- add_model: {{name: wsg, file: "{package_url("wsg50")}"}}
- add_weld: {{parent: iiwa::iiwa_link_7_flange, child: wsg::body}}
- add_model: {{name: table, file: "{package_url("table")}"}}
- add_model: {{name: box, file: "{package_url("sugar_box")}"}}
"""
    plant = MultibodyPlant(0.001)
    parser = Parser(plant)
    add_package(parser.package_map())
    add_package(parser.package_map())  # idempotent
    ProcessModelDirectives(LoadModelDirectivesFromString(directives), plant, parser)
    plant.Finalize()
    assert plant.num_actuators() == 9
    assert plant.HasBodyNamed("sugar_box")


def test_iiwa_kinematics_and_limits() -> None:
    plant = MultibodyPlant(0.001)
    iiwa = _add(plant, "iiwa14")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("iiwa_link_0", iiwa))
    plant.Finalize()
    joints = [plant.GetJointByName(f"iiwa_joint_{i}", iiwa) for i in range(1, 8)]
    assert all(isinstance(j, RevoluteJoint) for j in joints)
    assert plant.num_positions(iiwa) == 7
    np.testing.assert_allclose(plant.GetPositionUpperLimits(), np.radians(ARM_POSITION_LIMITS_DEG), atol=1e-6)
    np.testing.assert_allclose(plant.GetPositionLowerLimits(), -np.radians(ARM_POSITION_LIMITS_DEG), atol=1e-6)
    np.testing.assert_allclose(plant.GetVelocityUpperLimits(), np.radians(ARM_VELOCITY_LIMITS_DEG), atol=1e-6)
    np.testing.assert_allclose(plant.GetEffortUpperLimits(), ARM_EFFORT_LIMITS)
    masses = [plant.GetBodyByName(f"iiwa_link_{i}", iiwa).default_mass() for i in range(8)]
    np.testing.assert_allclose(masses, [5, 4, 4, 3, 2.7, 1.7, 1.8, 0.3])

    context = plant.CreateDefaultContext()
    flange = plant.GetFrameByName("iiwa_link_7_flange", iiwa)
    np.testing.assert_allclose(flange.CalcPoseInWorld(context).translation(), [0, 0, FLANGE_HEIGHT_M], atol=1e-9)
    # KUKA's sign convention: this classic pose points the flange straight down, in front of the robot.
    plant.SetPositions(context, iiwa, _vec(np.radians([0, 30, 0, -60, 0, 90, 0]).tolist()))
    X_WF = flange.CalcPoseInWorld(context)
    np.testing.assert_allclose(X_WF.rotation().matrix()[:, 2], [0, 0, -1], atol=1e-9)
    assert X_WF.translation()[0] > 0.5


def test_arm_and_gripper_are_pd_actuated() -> None:
    _, plant, _ = _builder()
    iiwa, wsg = _add_robot(plant)
    plant.Finalize()
    assert plant.num_actuated_dofs(iiwa) == 7
    assert plant.num_actuated_dofs(wsg) == 2
    assert plant.get_desired_state_input_port(iiwa).size() == 14
    assert plant.get_desired_state_input_port(wsg).size() == 4
    for index in plant.GetJointActuatorIndices():
        actuator = plant.get_joint_actuator(index)
        assert actuator.has_controller()
        assert actuator.get_controller_gains().p > 0 and actuator.get_controller_gains().d > 0
    context = plant.CreateDefaultContext()
    X_WG = plant.GetFrameByName("grasp", wsg).CalcPoseInWorld(context)
    np.testing.assert_allclose(X_WG.translation(), [0, 0, FLANGE_HEIGHT_M + GRASP_IN_FLANGE_M], atol=1e-9)


def _simulate_robot(q_arm: Sequence[float], width_m: float, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Robot alone, PD commands held, gravity off for the robot (the real iiwa compensates its own and its
    payload's; in simulation that is the job of a feed-forward torque); returns the final q of arm and gripper."""
    builder, plant, _ = _builder()
    iiwa, wsg = _add_robot(plant)
    plant.set_gravity_enabled(iiwa, False)
    plant.set_gravity_enabled(wsg, False)
    plant.Finalize()
    for instance, q_d in ((iiwa, list(q_arm)), (wsg, [width_m / 2, width_m / 2])):
        source = builder.AddSystem(ConstantVectorSource(_vec(q_d + [0.0] * len(q_d))))
        builder.Connect(source.get_output_port(), plant.get_desired_state_input_port(instance))
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(duration_s)
    plant_context = plant.GetMyContextFromRoot(simulator.get_context())
    return np.asarray(plant.GetPositions(plant_context, iiwa)), np.asarray(plant.GetPositions(plant_context, wsg))


def test_pd_commands_are_tracked() -> None:
    q_arm = [0.0, 0.1, 0.0, -1.2, 0.0, 1.6, 0.0]
    q_iiwa, q_wsg = _simulate_robot(q_arm, width_m=0.06, duration_s=1.0)
    np.testing.assert_allclose(q_iiwa, q_arm, atol=2e-3)
    assert abs(q_wsg.sum() - 0.06) < 2e-3  # width = q_left + q_right
    np.testing.assert_allclose(q_wsg, [0.03, 0.03], atol=1e-3)


def _rest_on_table(name: str, X_WO: RigidTransform, duration_s: float = 1.0) -> RigidTransform:
    builder, plant, _ = _builder()
    _add(plant, "table")  # static: the parser welds it to the world at its model frame
    body = plant.GetBodyByName(name, _add(plant, name))
    plant.Finalize()
    simulator = Simulator(builder.Build())
    plant_context = plant.GetMyContextFromRoot(simulator.get_mutable_context())
    plant.SetFreeBodyPose(plant_context, body, X_WO)
    simulator.AdvanceTo(duration_s)
    return plant.EvalBodyPoseInWorld(plant_context, body)


def test_sugar_box_comes_to_rest_flat_on_the_table() -> None:
    half_height = SUGAR_BOX_SIZE[2] / 2
    X_WO = _rest_on_table("sugar_box", _pose([0.6, 0.1, half_height + 0.01], rpy=[0, 0, 0.3]))
    np.testing.assert_allclose(X_WO.translation(), [0.6, 0.1, half_height], atol=5e-4)
    np.testing.assert_allclose(RollPitchYaw(X_WO.rotation()).vector(), [0, 0, 0.3], atol=2e-3)


def test_plate_comes_to_rest_flat_on_the_table() -> None:
    X_WO = _rest_on_table("plate", _pose([0.7, -0.2, 0.01 + 0.01]))
    np.testing.assert_allclose(X_WO.translation(), [0.7, -0.2, 0.01], atol=5e-4)
    np.testing.assert_allclose(X_WO.rotation().matrix()[:, 2], [0, 0, 1], atol=2e-3)


class _CarriageRamp(LeafSystem):
    """Desired state of the gripper on a pushing carriage: fingers closed, carriage moving at speed_m_s."""

    def __init__(self, speed_m_s: float) -> None:
        super().__init__()
        self._speed = speed_m_s
        self.DeclareVectorOutputPort("x_d", 6, self._calc)

    def _calc(self, context: Context, output: BasicVector) -> None:
        t = context.get_time()
        output.SetFromVector(_vec([0.0, 0.0, self._speed * t, 0.0, 0.0, self._speed]))  # [q_l, q_r, x, v...]


def test_closed_fingers_push_the_box_without_passing_through_it() -> None:
    builder, plant, _ = _builder()
    _add(plant, "table")
    wsg = _add(plant, "wsg50")
    box = plant.GetBodyByName("sugar_box", _add(plant, "sugar_box"))
    # The gripper rides a PD-driven carriage along world x, fingers pointing down, tips 5 mm above the table.
    rail = plant.AddFrame(FixedOffsetFrame("rail", plant.world_frame(), _pose([0.3, 0, 0.153 + 0.005], [np.pi, 0, 0])))
    joint = plant.AddJoint(PrismaticJoint("carriage", rail, plant.GetFrameByName("body", wsg), _vec([1, 0, 0])))
    plant.AddJointActuator("carriage", joint, 1000.0).set_controller_gains(PdControllerGains(p=20000.0, d=500.0))
    plant.set_gravity_enabled(wsg, False)
    plant.Finalize()
    plant.SetDefaultFloatingBaseBodyPose(box, _pose([0.5, 0.0, SUGAR_BOX_SIZE[2] / 2]))
    ramp = builder.AddSystem(_CarriageRamp(speed_m_s=0.1))
    builder.Connect(ramp.get_output_port(), plant.get_desired_state_input_port(wsg))
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(3.0)
    context = plant.GetMyContextFromRoot(simulator.get_context())
    X_WB = plant.EvalBodyPoseInWorld(context, box)
    p_WF = plant.EvalBodyPoseInWorld(context, plant.GetBodyByName("right_finger", wsg)).translation()
    finger_front_x = p_WF[0] + 0.02  # the right finger's outer face leads
    box_back_x = X_WB.translation()[0] - SUGAR_BOX_SIZE[0] / 2
    assert box_back_x - finger_front_x == pytest.approx(0.0, abs=1e-3)  # in contact, not through it
    assert X_WB.translation()[0] > 0.65  # pushed ~0.2 m
    assert abs(X_WB.translation()[2] - SUGAR_BOX_SIZE[2] / 2) < 5e-4
    assert abs(RollPitchYaw(X_WB.rotation()).yaw_angle()) < np.radians(1.0)


def test_committed_box_mesh_is_what_the_generator_writes() -> None:
    """`sugar_box.obj`/`.mtl` are `make_textures.py`'s output (rerun it after changing either)."""
    expected_obj = box_obj(SUGAR_BOX_SIZE, sugar_box_layout(), (1024, 1024), "sugar_box.mtl", "sugar_box")
    assert (MODELS_DIR / "sugar_box.obj").read_text() == expected_obj
    assert (MODELS_DIR / "sugar_box.mtl").read_text() == mtl("sugar_box", "sugar_box_texture.png")
    with Image.open(MODELS_DIR / "sugar_box_texture.png") as atlas:
        assert atlas.size == (1024, 1024)
    assert (MODELS_DIR / "sugar_box_texture.png").stat().st_size < 1_500_000


def _obj_vertices(path: Path) -> np.ndarray:
    rows = [line.split()[1:4] for line in path.read_text().splitlines() if re.match(r"v\s", line)]
    return np.asarray(rows, dtype=float)  # (N, 3)


def test_sugar_box_visual_mesh_matches_its_collision_box() -> None:
    _, plant, scene_graph = _builder()
    body = plant.GetBodyByName("sugar_box", _add(plant, "sugar_box"))
    plant.Finalize()
    inspector = scene_graph.model_inspector()
    shapes = [inspector.GetShape(g) for g in plant.GetCollisionGeometriesForBody(body)]
    (box,) = [s for s in shapes if isinstance(s, Box)]
    (visual,) = plant.GetVisualGeometriesForBody(body)
    mesh = inspector.GetShape(visual)
    assert isinstance(mesh, Mesh)
    vertices = _obj_vertices(Path(mesh.source().path()))
    np.testing.assert_allclose(box.size(), SUGAR_BOX_SIZE)
    np.testing.assert_allclose(vertices.max(axis=0), np.asarray(box.size()) / 2, atol=1e-9)
    np.testing.assert_allclose(vertices.min(axis=0), -np.asarray(box.size()) / 2, atol=1e-9)
    assert inspector.GetPoseInFrame(visual).IsExactlyIdentity()


def test_sugar_box_renders_textured_and_labelled() -> None:
    builder, plant, scene_graph = _builder()
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    table = plant.GetBodyByName("table_top", _add(plant, "table"))
    body = plant.GetBodyByName("sugar_box", _add(plant, "sugar_box"))
    plant.Finalize()
    plant.SetDefaultFloatingBaseBodyPose(body, _pose([0.5, 0.0, SUGAR_BOX_SIZE[2] / 2], rpy=[0, 0, 0.4]))
    core = RenderCameraCore("vtk", CameraInfo(320, 240, np.pi / 3), ClippingRange(0.05, 5.0), RigidTransform())
    # 0.43 m above the box's top face, looking straight down (camera z along -world z).
    camera = RgbdSensor(
        scene_graph.world_frame_id(),
        _pose([0.5, 0.0, 0.45], rpy=[np.pi, 0, 0]),
        ColorRenderCamera(core),
        DepthRenderCamera(core, DepthRange(0.05, 5.0)),
    )
    builder.AddSystem(camera)
    builder.Connect(scene_graph.get_query_output_port(), camera.query_object_input_port())
    diagram = builder.Build()
    camera_context = camera.GetMyContextFromRoot(diagram.CreateDefaultContext())
    color_image: Any = camera.color_image_output_port().Eval(camera_context)
    label_image: Any = camera.label_image_output_port().Eval(camera_context)
    rgb = np.asarray(color_image.data)[..., :3]  # (240, 320, 3)
    label = np.asarray(label_image.data)[..., 0]  # (240, 320)

    on_box = label == int(body.index())
    assert 3000 < on_box.sum() < 240 * 320 / 2  # the top face, 0.175 x 0.089 m at 0.43 m
    box_pixels = rgb[on_box].astype(int)  # (N, 3)
    assert len(np.unique(box_pixels // 16, axis=0)) > 150  # distinct colours, 16 levels per channel
    assert box_pixels.std(axis=0).mean() > 40
    table_pixels = rgb[label == int(table.index())].astype(int)
    assert len(table_pixels) > 240 * 320 / 2
    assert table_pixels.std(axis=0).mean() < 10  # its wood grain is subtle


def test_robot_has_visual_and_collision_geometry() -> None:
    _, plant, scene_graph = _builder()
    _add_robot(plant)
    plant.Finalize()
    inspector = scene_graph.model_inspector()
    assert inspector.NumGeometriesWithRole(Role.kPerception) >= 8 + 3
    for name in [f"iiwa_link_{i}" for i in range(8)] + ["body", "left_finger", "right_finger"]:
        body = plant.GetBodyByName(name)
        assert plant.GetVisualGeometriesForBody(body), name
        assert plant.GetCollisionGeometriesForBody(body), name
    for name in ("left_finger", "right_finger"):
        geometries = plant.GetCollisionGeometriesForBody(plant.GetBodyByName(name))
        assert sum(isinstance(inspector.GetShape(g), Box) for g in geometries) == 1
