"""The station as a user of the simulator relies on it: named ports, exact camera geometry, clamped control."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydrake.math import RigidTransform, RollPitchYaw

from sim.commands import clamp_setpoint, rotation_vector, setpoint_from_action
from sim.object_points import object_points_O, project
from sim.scenario import ControllerConfig, ScenarioError, load_scenario, loads_scenario
from sim.simulation import Observation, StationSim
from sim.task_runtime import ObjectConfig

SCENARIO_YAML = """
task: reach_tr
cameras:
  - {name: left, eye_W: [0.98, 0.38, 0.5], target_W: [0.6, 0.0, 0.0], width: 160, height: 120}
  - {name: right, eye_W: [0.98, -0.38, 0.5], target_W: [0.6, 0.0, 0.0], width: 160, height: 120}
seed: 3
"""


@pytest.fixture(scope="module")
def sim() -> Iterator[StationSim]:
    yield StationSim(loads_scenario(SCENARIO_YAML))


def test_builder_exports_named_ports(sim: StationSim) -> None:
    d = sim.station.diagram
    inputs = {d.get_input_port(i).get_name() for i in range(d.num_input_ports())}
    outputs = {d.get_output_port(i).get_name() for i in range(d.num_output_ports())}
    assert inputs == {"X_WE_cmd", "gripper_width_cmd", "object_wrench_W"}
    assert {"iiwa_state", "wsg_state", "object_state", "left_rgb", "left_depth_mm", "right_label"} <= outputs


def test_scenario_errors_name_the_field(tmp_path: object) -> None:
    with pytest.raises(ScenarioError, match=r"cameras\.0\.width"):
        loads_scenario("task: reach_t\ncameras: [{name: a, eye_W: [1, 0, 1], target_W: [0, 0, 0], width: -3}]")
    with pytest.raises(ScenarioError, match="unknown task 'juggle'"):
        loads_scenario("task: juggle")
    with pytest.raises(ScenarioError, match="physics_step_s"):
        loads_scenario("task: reach_t\nphysics_step_s: 1.0")
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario("/nonexistent/scenario.yaml")


def _visible(points_W: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, X_WC: np.ndarray) -> np.ndarray:
    """Mask of points whose camera depth matches the depth image (not occluded), and the pixels."""
    uv = project(points_W, K, X_WC)
    X_CW = np.linalg.inv(X_WC)
    z = (X_CW[:3, :3] @ points_W.T).T[:, 2] + X_CW[2, 3]
    px = np.round(uv).astype(int)
    h, w = depth_mm.shape
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    seen = np.zeros(len(points_W), bool)
    seen[inside] = np.abs(depth_mm[px[inside, 1], px[inside, 0]] / 1000.0 - z[inside]) < 0.004
    return seen


def _observe(sim: StationSim, config: ObjectConfig) -> Observation:
    sim.reset(config)
    return sim.observe(render=True)


configs = st.builds(
    ObjectConfig,
    x=st.floats(-0.05, 0.05),
    y=st.floats(-0.2, 0.2),
    yaw_deg=st.floats(-30, 30),
)
few = settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@few
@given(config=configs)
def test_true_object_points_project_onto_the_object_label(sim: StationSim, config: ObjectConfig) -> None:
    obs = _observe(sim, config)
    X_WO = obs.object_pose()
    points_W = (X_WO.rotation().matrix() @ object_points_O("sugar_box").T).T + X_WO.translation()
    for cam in sim.cameras:
        frame = obs.cameras[cam.name]
        seen = _visible(points_W, frame.depth_mm, cam.K, cam.X_WC)
        assert seen.sum() >= 4, f"too few object points visible in {cam.name}"
        px = np.round(project(points_W[seen], cam.K, cam.X_WC)).astype(int)
        assert np.all(frame.label[px[:, 1], px[:, 0]] == sim.station.label_object)


def _backproject(depth_mm: np.ndarray, K: np.ndarray, X_WC: np.ndarray, uv: np.ndarray) -> np.ndarray:
    z = depth_mm[uv[:, 1], uv[:, 0]] / 1000.0
    rays = np.linalg.inv(K) @ np.column_stack([uv, np.ones(len(uv))]).T
    p_C = (rays * z).T
    return (X_WC[:3, :3] @ p_C.T).T + X_WC[:3, 3]


@few
@given(config=configs)
def test_depth_reprojection_from_one_camera_lands_on_the_same_object_point_in_the_other(
    sim: StationSim, config: ObjectConfig
) -> None:
    obs = _observe(sim, config)
    a, b = sim.cameras
    fa, fb = obs.cameras[a.name], obs.cameras[b.name]
    vs, us = np.nonzero((fa.label == sim.station.label_object) & (fa.depth_mm > 0))
    uv_a = np.column_stack([us, vs])
    p_W = _backproject(fa.depth_mm, a.K, a.X_WC, uv_a)
    seen = _visible(p_W, fb.depth_mm, b.K, b.X_WC)
    assert seen.sum() > 20
    uv_b = project(p_W[seen], b.K, b.X_WC)
    px_b = np.round(uv_b).astype(int)
    # Rounding at the silhouette can land a bottom-edge point on the table beside it: allow a thin margin.
    assert np.mean(fb.label[px_b[:, 1], px_b[:, 0]] == sim.station.label_object) > 0.95
    # B's own depth at the projected pixel gives back the same object point, to within a pixel's footprint.
    q_W = _backproject(fb.depth_mm, b.K, b.X_WC, px_b)
    X_OW = obs.object_pose().inverse().GetAsMatrix4()
    p_O = (X_OW[:3, :3] @ p_W[seen].T).T + X_OW[:3, 3]
    q_O = (X_OW[:3, :3] @ q_W.T).T + X_OW[:3, 3]
    depth_b = np.linalg.norm(q_W - b.X_WC[:3, 3], axis=1)
    one_pixel_m = depth_b / b.K[0, 0]
    assert np.median(np.linalg.norm(p_O - q_O, axis=1) / one_pixel_m) < 1.0


def test_recorded_hand_pose_is_forward_kinematics_of_the_recorded_joints(sim: StationSim) -> None:
    obs = _observe(sim, ObjectConfig(0.0, 0.0, 0.0))
    ctrl = sim.station.controller_plant
    context = ctrl.CreateDefaultContext()
    ctrl.SetPositions(context, obs.q)
    X_W7 = ctrl.CalcRelativeTransform(context, ctrl.world_frame(), ctrl.GetFrameByName("iiwa_link_7"))
    X_7E = ctrl.CalcRelativeTransform(context, ctrl.GetFrameByName("iiwa_link_7"), sim.station.ee_frame)
    np.testing.assert_allclose((X_W7 @ X_7E).GetAsMatrix4(), obs.X_WE.GetAsMatrix4(), atol=1e-6)
    np.testing.assert_allclose((X_W7.inverse() @ obs.X_WE).GetAsMatrix4(), X_7E.GetAsMatrix4(), atol=1e-6)


def test_controller_reaches_a_commanded_pose_within_the_per_step_clamps(sim: StationSim) -> None:
    obs = sim.reset(ObjectConfig(0.0, 0.0, 0.0))
    start = obs.X_WE
    goal = RigidTransform(
        RollPitchYaw(0.0, 0.0, np.deg2rad(15.0)).ToRotationMatrix() @ start.rotation(),
        start.translation() + np.array([0.08, -0.1, -0.1]),
    )
    limits = sim.scenario.controller
    previous = start
    for _ in range(40):
        sim.command_setpoint(goal, 0.03)
        step_cmd = sim.X_WE_cmd
        assert np.linalg.norm(step_cmd.translation() - previous.translation()) <= limits.max_step_translation_m + 1e-9
        sim.advance()
        previous = sim.hand_pose()
    final = sim.hand_pose()
    assert np.linalg.norm(final.translation() - goal.translation()) < 1e-3
    angle = (goal.rotation().inverse() @ final.rotation()).ToAngleAxis().angle()
    assert np.rad2deg(angle) < 0.1
    assert abs(sim.gripper_width() - 0.03) < 2e-3


@settings(max_examples=200, deadline=None)
@given(
    action=st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7),
    x=st.floats(0.3, 0.9),
    y=st.floats(-0.4, 0.4),
    z=st.floats(0.01, 0.5),
)
def test_clamps_bound_every_command(action: list[float], x: float, y: float, z: float) -> None:
    limits = ControllerConfig()
    X_WE = RigidTransform(RollPitchYaw(np.pi, 0.0, np.pi), [x, y, z])
    X_cmd, width = setpoint_from_action(X_WE, np.asarray(action))
    clamped = clamp_setpoint(X_WE, X_cmd, width, limits)
    p = clamped.X_WE_cmd.translation()
    assert np.linalg.norm(p - X_WE.translation()) <= limits.max_step_translation_m + 1e-9
    assert np.all(p >= np.asarray(limits.workspace_min_W) - 1e-9) and np.all(
        p <= np.asarray(limits.workspace_max_W) + 1e-9
    )
    dR = clamped.X_WE_cmd.rotation() @ X_WE.rotation().inverse()
    assert np.rad2deg(np.linalg.norm(rotation_vector(dR))) <= limits.max_step_rotation_deg + 1e-6
    assert limits.gripper_min_width_m <= clamped.width_m <= limits.gripper_max_width_m


def test_parallel_rendering_gives_the_same_images() -> None:
    scenario = loads_scenario(SCENARIO_YAML)
    here, pooled = StationSim(scenario), StationSim(scenario, parallel_render=True)
    try:
        for sim in (here, pooled):
            sim.reset(ObjectConfig(0.02, -0.05, 12.0))
            sim.command_setpoint(sim.hand_pose(), 0.04)
            sim.advance()
        here.begin_render()
        pooled.begin_render()
        a, b = here.end_render(), pooled.end_render()
        assert a.keys() == b.keys() == {"left", "right"}
        for name in a:
            np.testing.assert_array_equal(a[name].rgb, b[name].rgb)
            np.testing.assert_array_equal(a[name].depth_mm, b[name].depth_mm)
            np.testing.assert_array_equal(a[name].label, b[name].label)
    finally:
        pooled.close()


def test_without_label_images_the_same_images_come_without_labels() -> None:
    scenario = loads_scenario(SCENARIO_YAML)
    bare = scenario.model_copy(update={"render_labels": False})
    full, here, pooled = StationSim(scenario), StationSim(bare), StationSim(bare, parallel_render=True)
    try:
        frames = []
        for sim in (full, here, pooled):
            sim.reset(ObjectConfig(0.02, -0.05, 12.0))
            frames.append(sim.observe(render=True).cameras)
        for name in ("left", "right"):
            assert frames[0][name].label is not None
            for frame in (frames[1][name], frames[2][name]):
                assert frame.label is None
                np.testing.assert_array_equal(frame.rgb, frames[0][name].rgb)
                np.testing.assert_array_equal(frame.depth_mm, frames[0][name].depth_mm)
    finally:
        pooled.close()


def test_commands_changed_between_control_periods_take_effect(sim: StationSim) -> None:
    # The gripper and wrench systems compute their outputs only when their inputs change: a change must reach
    # the plant at the next physics step, and the last value must hold until changed.
    sim.reset(ObjectConfig(0.0, 0.0, 0.0))
    sim.command_setpoint(sim.hand_pose(), 0.02)
    sim.advance(1.0)
    assert sim.gripper_width() == pytest.approx(0.02, abs=2e-3)
    sim.command_setpoint(sim.hand_pose(), 0.08)
    sim.advance(1.0)
    assert sim.gripper_width() == pytest.approx(0.08, abs=2e-3)
    start = sim.object_pose().translation()
    sim.advance(0.3)
    np.testing.assert_allclose(sim.object_pose().translation(), start, atol=1e-4)  # nothing pushes yet
    sim.set_object_wrench(np.array([0.0, 0.0, 0.0, 0.0, 3.0, 0.0]))  # 3 N along +y
    sim.advance(0.3)
    pushed = sim.object_pose().translation()
    assert pushed[1] - start[1] > 0.005
    sim.set_object_wrench(np.zeros(6))
    sim.advance(0.5)
    resting = sim.object_pose().translation()
    sim.advance(0.3)
    np.testing.assert_allclose(sim.object_pose().translation(), resting, atol=1e-4)  # the push has stopped


def test_the_table_back_projects_onto_its_plane(sim: StationSim) -> None:
    obs = _observe(sim, ObjectConfig(0.0, 0.3, 0.0))
    table = int(sim.station.plant.GetBodyByName("table_top").index())
    for cam in sim.cameras:
        frame = obs.cameras[cam.name]
        vs, us = np.nonzero((frame.label == table) & (frame.depth_mm > 0))
        p_W = _backproject(frame.depth_mm, cam.K, cam.X_WC, np.column_stack([us, vs]))
        # depth is stored in whole millimetres: the plane is recovered to about a millimetre
        assert abs(float(np.median(p_W[:, 2]))) < 1.5e-3


def _travel_after(sim: StationSim, step_m: float, after_s: float) -> float:
    """How far the hand has moved `after_s` into a control period that commands a `step_m` step along +x."""
    obs = sim.reset(ObjectConfig(0.0, 0.0, 0.0))
    sim.advance(0.5)  # settled
    start = sim.hand_pose().translation()
    sim.command_setpoint(RigidTransform(obs.X_WE.rotation(), start + np.array([step_m, 0.0, 0.0])), 0.05)
    sim.advance(after_s)
    return float(sim.hand_pose().translation()[0] - start[0])


def test_a_command_is_tracked_as_a_ramp_over_its_control_period(sim: StationSim) -> None:
    """The setpoint moves from the previous command to the new one over one control period (constant hand
    speed, so a pushed object moves with the hand instead of being struck and sliding on); without the ramp the
    hand runs the whole step in a burst at the start of the period."""
    ramp = StationSim(loads_scenario(SCENARIO_YAML + "controller: {setpoint_ramp: true}\n"))
    step, period = 0.015, ramp.control_dt
    halfway = _travel_after(ramp, step, period / 2.0)
    assert 0.2 * step < halfway < 0.7 * step
    assert _travel_after(ramp, step, period + 0.05) == pytest.approx(step, abs=1.5e-3)  # then it is there
    burst = StationSim(loads_scenario(SCENARIO_YAML + "controller: {setpoint_ramp: false}\n"))
    assert _travel_after(burst, step, period / 2.0) > 0.9 * step


def test_the_push_tasks_track_ramps_and_the_reach_tasks_steps_unless_the_scenario_says() -> None:
    from sim.scenario import scenario_for_task

    assert {t: scenario_for_task(t).ramps_setpoints for t in ("reach_t", "reach_tr", "push_box", "push_plate")} == {
        "reach_t": False,
        "reach_tr": False,
        "push_box": True,
        "push_plate": True,
    }
    assert loads_scenario(SCENARIO_YAML + "controller: {setpoint_ramp: true}\n").ramps_setpoints
