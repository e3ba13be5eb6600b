"""The teleop loop: commands move the arm through the clamps, one client controls, a silent controller holds still."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import trimesh
from pydrake.math import RigidTransform

from server.viser_app.drake_geometry import body_poses, station_geometry
from server.viser_app.recording import TaskChoice
from server.viser_app.teleop import MAX_LEAD_M, TeleopSession
from sim.simulation import StationSim
from sim.task_runtime import ObjectConfig
from sim.tasks import paper_tasks

HOLD_S = 0.5


class Clock:
    """A clock the test moves by hand, so "stale" never depends on how busy the machine is."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def session(clock: Clock) -> Iterator[TeleopSession]:
    tasks = {name: TaskChoice(name, None, config) for name, (config, _) in paper_tasks().items()}
    s = TeleopSession(tasks, "reach_t", hold_after_s=HOLD_S, clock=clock)
    yield s
    s.close()


def simulated(session: TeleopSession) -> StationSim:
    assert isinstance(session.sim, StationSim)
    return session.sim


def hand(session: TeleopSession) -> np.ndarray:
    return np.asarray(session.sim.hand_pose().translation())


def test_jogging_moves_the_hand_and_both_cameras_stream(session: TeleopSession, clock: Clock) -> None:
    session.take_control(1)
    start = hand(session)
    for _ in range(8):
        assert session.jog(1, dp_W=(0.01, 0.0, 0.0))
        snapshot = session.tick()
        clock.now += 0.1
    moved = hand(session) - start
    assert moved[0] > 0.05, moved
    assert abs(moved[1]) < 0.01 and abs(moved[2]) < 0.01, moved
    assert not snapshot.holding
    assert set(snapshot.images) == {"left", "right"}
    assert snapshot.images["left"].shape == (120, 160, 3)
    assert snapshot.body_poses, "no body poses to draw"


def test_yaw_keys_turn_the_hand_about_vertical(session: TeleopSession, clock: Clock) -> None:
    session.take_control(1)
    R0 = session.sim.hand_pose().rotation()
    for _ in range(5):
        session.jog(1, dyaw_deg=4.0)
        session.tick()
        clock.now += 0.1
    dR = session.sim.hand_pose().rotation() @ R0.inverse()
    aa = dR.ToAngleAxis()
    assert np.rad2deg(aa.angle()) > 10.0
    assert abs(abs(aa.axis()[2]) - 1.0) < 0.05, aa.axis()


def test_a_far_target_is_clamped_per_step_and_kept_inside_the_workspace(session: TeleopSession) -> None:
    session.take_control(1)
    before = hand(session)
    far = RigidTransform(session.sim.hand_pose().rotation(), before + np.array([0.0, 0.0, -2.0]))
    assert session.set_target(1, far)
    snapshot = session.tick()
    limits = session.sim.scenario.controller
    step = np.asarray(session.sim.X_WE_cmd.translation()) - before
    assert np.linalg.norm(step) <= limits.max_step_translation_m + 1e-9
    assert snapshot.clamped
    target = snapshot.X_WE_target[:3, 3]
    assert target[2] >= limits.workspace_min_W[2] - 1e-9
    assert np.linalg.norm(target - np.asarray(session.sim.X_WE_cmd.translation())) <= MAX_LEAD_M + 0.03


def test_the_arm_holds_still_when_the_controller_stops_sending(session: TeleopSession, clock: Clock) -> None:
    session.take_control(1)
    far = RigidTransform(session.sim.hand_pose().rotation(), hand(session) + np.array([0.08, 0.0, 0.0]))
    session.set_target(1, far)
    session.tick()
    clock.now += 0.1
    assert not session.tick().holding  # still moving towards the target
    clock.now += HOLD_S + 0.1  # then nothing more from the browser
    snapshot = session.tick()
    assert snapshot.holding
    assert np.allclose(snapshot.X_WE_target, session.sim.X_WE_cmd.GetAsMatrix4(), atol=1e-9)
    for _ in range(3):  # settle
        session.tick()
    rest = hand(session)
    for _ in range(5):
        session.tick()
    assert np.linalg.norm(hand(session) - rest) < 1e-3
    assert hand(session)[0] < far.translation()[0] - 0.01  # it did not go on to the old target


def test_a_disconnected_controller_stops_the_arm(session: TeleopSession, clock: Clock) -> None:
    session.take_control(1)
    session.jog(1, dp_W=(0.02, 0.0, 0.0))
    assert not session.tick().holding
    session.release(1)
    snapshot = session.tick()
    assert snapshot.holding and snapshot.controller_id is None
    assert not session.jog(1, dp_W=(0.02, 0.0, 0.0))


def test_one_client_controls_and_the_others_watch(session: TeleopSession, clock: Clock) -> None:
    session.take_control(1)
    target_before = session.tick().X_WE_target
    assert not session.jog(2, dp_W=(0.02, 0.0, 0.0))
    assert not session.reset(2)
    assert not session.push(2)
    assert not session.start_recording(2)
    assert np.allclose(session.tick().X_WE_target, target_before)
    session.take_control(2)  # "take control"
    assert not session.jog(1, dp_W=(0.02, 0.0, 0.0))
    assert session.jog(2, dp_W=(0.02, 0.0, 0.0))
    assert session.tick().controller_id == 2


def test_reset_samples_the_train_distribution_or_takes_a_typed_configuration(session: TeleopSession) -> None:
    session.take_control(1)
    train = session.task.config.train
    for _ in range(3):
        session.reset(1)
        snapshot = session.tick()
        c = snapshot.object_config
        assert abs(c.x - train.mean_xy[0]) <= train.half_extent_xy[0]
        assert abs(c.y - train.mean_xy[1]) <= train.half_extent_xy[1]
    session.reset(1, ObjectConfig(0.03, -0.1, 0.0))
    snapshot = session.tick()
    assert snapshot.object_config == ObjectConfig(0.03, -0.1, 0.0)
    X_WO = simulated(session).object_pose().translation()
    nominal = session.sim.scenario.object_nominal_W
    assert np.allclose(X_WO[:2], [nominal[0] + 0.03, nominal[1] - 0.1], atol=0.005)


def test_the_push_button_moves_the_object(session: TeleopSession) -> None:
    session.take_control(1)
    before = np.asarray(simulated(session).object_pose().translation())
    session.push(1)
    snapshot = session.tick()
    assert any(m.startswith("push") for m in snapshot.messages)
    for _ in range(3):
        session.tick()
    assert np.linalg.norm(np.asarray(simulated(session).object_pose().translation())[:2] - before[:2]) > 0.002


def test_switching_task_rebuilds_the_station(session: TeleopSession) -> None:
    session.take_control(1)
    assert session.select_task(1, "push_plate")
    snapshot = session.tick()
    assert snapshot.task == "push_plate" and snapshot.geometry_version == 1
    assert any(key.startswith("plate") for key in snapshot.body_poses)


def test_the_drawn_station_has_the_arm_the_gripper_the_table_and_the_object(session: TeleopSession) -> None:
    geometry = station_geometry(session.sim)
    models = {g.body.split("/")[0] for g in geometry}
    assert {"iiwa14", "wsg50", "table", "sugar_box"} <= models, models
    poses = body_poses(session.sim)
    assert all(g.body in poses for g in geometry)
    box = next(g for g in geometry if g.body.startswith("sugar_box"))
    assert isinstance(box.mesh.visual, trimesh.visual.TextureVisuals)  # the textured box, as the cameras see it


def test_the_gripper_follows_its_slider_and_keys(session: TeleopSession, clock: Clock) -> None:
    session.take_control(1)
    start = session.sim.gripper_width()
    assert session.set_gripper(1, 0.10)  # the slider
    for _ in range(10):
        snapshot = session.tick()
        clock.now += 0.1
        session.nudge_gripper(1, 0.0)  # keeps commanding, as a held key does
    opened = snapshot.gripper_width_m
    assert opened > start + 0.02, (start, opened)
    for _ in range(10):
        assert session.nudge_gripper(1, -0.01)  # the "close" key
        snapshot = session.tick()
        clock.now += 0.1
    assert snapshot.gripper_target_m < 0.10 - 0.05
    assert snapshot.gripper_width_m < opened - 0.02
    assert not session.set_gripper(2, 0.0)  # a watcher cannot move it
