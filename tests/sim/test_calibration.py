"""Camera calibration with a ChArUco board in the gripper: the geometry on exact synthetic views (no rendering), the
calibration file's format and refusals, and the whole run in the Drake station, checked against the true X_WC."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image
from pydrake.math import RigidTransform, RollPitchYaw

from sim.calibration.board import BOARD, X_GB
from sim.calibration.calibration_file import (
    CalibrationFileError,
    camera_poses,
    dumps_calibration,
    load_calibration,
    parse_calibration,
    write_calibration,
)
from sim.calibration.detection import BoardDetector, BoardView, board_pose, from_rvec_tvec, project_points, to_rvec_tvec
from sim.calibration.hand_eye import CalibrationError, HandEyeView, inverse, solve_eye_to_hand
from sim.calibration.poses import board_in_hand_design, hand_pose_candidates
from sim.calibration.session import (
    CameraToCalibrate,
    calibrate_camera,
    calibrate_cameras,
    calibration_file,
    pose_error,
    split_views,
)
from sim.calibration.sim_rig import SimCalibrationRig
from sim.models import MODELS_DIR
from sim.models.make_textures import box_obj, charuco_plate, mtl
from sim.scenario import loads_scenario, scenario_for_task
from sim.station import build_station, intrinsics, look_at

K_640 = np.array([[615.0, 0.0, 319.5], [0.0, 615.0, 239.5], [0.0, 0.0, 1.0]])
DISTORTION = np.array([-0.04, 0.012, 0.0008, -0.0005, 0.0])  # a RealSense-like lens, to exercise the model
X_WC_TRUE = look_at((0.98, 0.38, 0.5), (0.6, 0.0, 0.0)).GetAsMatrix4()
X_EB_TRUE = RigidTransform(RollPitchYaw(0.05, -0.03, 0.02), [-0.08, 0.004, 0.075]).GetAsMatrix4()


def _pose(rpy: tuple[float, float, float], p: tuple[float, float, float]) -> np.ndarray:
    return np.asarray(RigidTransform(RollPitchYaw(*rpy), np.asarray(p, float)).GetAsMatrix4())


def synthetic_views(
    n: int, noise_px: float = 0.0, seed: int = 0, K: np.ndarray = K_640, distortion: np.ndarray = DISTORTION
) -> list[HandEyeView]:
    """Views of the board from known hand poses: its corners projected through X_WC_TRUE (no rendering)."""
    rng = np.random.default_rng(seed)
    views = []
    for _ in range(n):
        roll, pitch, yaw = rng.uniform(-0.45, 0.45, 3)
        X_CB = _pose((roll, pitch, yaw), (rng.uniform(-0.12, 0.0), rng.uniform(-0.09, 0.0), rng.uniform(0.4, 0.6)))
        X_WE = X_WC_TRUE @ X_CB @ inverse(X_EB_TRUE)
        p_B = BOARD.corners_B()
        uv = project_points(p_B @ X_CB[:3, :3].T + X_CB[:3, 3], K, distortion)
        corners = BoardView(ids=np.arange(len(p_B)), uv=uv + rng.normal(0.0, noise_px, uv.shape))
        views.append(HandEyeView(X_WE=X_WE, corners=corners, X_CB=board_pose(corners, K, distortion)))
    return views


CAMERA = CameraToCalibrate("left", K_640, DISTORTION, (640, 480), X_WC_TRUE)


# -- geometry, no rendering -----------------------------------------------------------------------------------


def test_exact_views_give_the_camera_and_the_board_in_hand_exactly() -> None:
    fit = solve_eye_to_hand(synthetic_views(8), K_640, DISTORTION)
    mm, deg = pose_error(fit.X_WC, X_WC_TRUE)
    assert mm < 1e-6 and deg < 1e-6
    mm, deg = pose_error(fit.X_EB, X_EB_TRUE)
    assert mm < 1e-6 and deg < 1e-6
    assert fit.rms_px < 1e-6


def test_noisy_corners_still_give_the_camera_within_a_millimetre_and_the_held_out_residual_shows_the_noise() -> None:
    result = calibrate_camera(CAMERA, synthetic_views(16, noise_px=0.3, seed=1))
    mm, deg = pose_error(result.fit.X_WC, X_WC_TRUE)
    assert mm < 1.0 and deg < 0.1
    residuals = result.calibration.residuals
    assert residuals.heldout_px is not None and residuals.heldout_mm is not None
    assert 0.2 < residuals.train_px < 0.6 and 0.2 < residuals.heldout_px < 0.8  # 0.3 px per axis: 0.42 px
    assert result.calibration.views.model_dump() == {"train": 12, "heldout": 4, "rejected": 0}


def test_a_hand_that_never_turns_is_refused() -> None:
    views = synthetic_views(6)
    R = views[0].X_WE[:3, :3]
    turned_not = []
    for v in views:
        X_WE = v.X_WE.copy()
        X_WE[:3, :3] = R
        turned_not.append(HandEyeView(X_WE=X_WE, corners=v.corners, X_CB=v.X_CB))
    with pytest.raises(CalibrationError, match="turn about two axes"):
        solve_eye_to_hand(turned_not, K_640, DISTORTION)
    with pytest.raises(CalibrationError, match="at least 3 views"):
        solve_eye_to_hand(views[:2], K_640, DISTORTION)


def test_views_are_split_with_a_quarter_held_out_spread_over_the_run() -> None:
    train, heldout = split_views(12)
    assert len(heldout) == 3 and 0 not in heldout and sorted(train + heldout) == list(range(12))
    train, heldout = split_views(4)
    assert len(train) == 3 and len(heldout) == 1 and 0 not in heldout
    with pytest.raises(CalibrationError, match="at least 4 views"):
        split_views(3)


# OpenCV's Rodrigues reads a rotation under ~1e-5 rad (0.0006 degrees) from a matrix as none: the round trip is
# checked from 1e-4 rad, far below what a calibration resolves. Derandomized: CI sees the same examples every run.
@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    st.tuples(*[st.floats(-3.0, 3.0)] * 3).filter(lambda w: 1e-4 < np.linalg.norm(w) < 3.1),
    st.tuples(*[st.floats(-2.0, 2.0)] * 3),
)
def test_rotation_vector_and_pose_round_trip(w: tuple[float, float, float], t: tuple[float, float, float]) -> None:
    X = from_rvec_tvec(np.asarray(w), np.asarray(t))
    np.testing.assert_allclose(X[:3, :3].T @ X[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(inverse(X) @ X, np.eye(4), atol=1e-12)
    rvec, tvec = to_rvec_tvec(X)
    np.testing.assert_allclose(from_rvec_tvec(rvec, tvec), X, atol=1e-9)


def test_the_detector_finds_every_corner_of_the_printed_board_where_the_board_frame_puts_it() -> None:
    image = BOARD.image(px_per_square=64)
    margin_px = round(BOARD.margin_m / BOARD.square_m * 64)
    view = BoardDetector().detect(image)
    assert view is not None and sorted(view.ids.tolist()) == list(range(BOARD.num_corners))
    # Corner (x, y) metres lies on a pixel boundary; pixel centres are at integers, so it is at boundary - 0.5.
    expected_uv = margin_px + BOARD.corners_B(view.ids)[:, :2] / BOARD.square_m * 64 - 0.5
    np.testing.assert_allclose(view.uv, expected_uv, atol=0.1)
    assert BoardDetector().detect(np.full((240, 320, 3), 200, np.uint8)) is None


def test_hand_poses_keep_the_hand_in_the_workspace_and_the_board_in_the_image() -> None:
    workspace = (np.array([0.25, -0.45, 0.0]), np.array([0.95, 0.45, 0.6]))
    poses = hand_pose_candidates(X_WC_TRUE, K_640, (640, 480), workspace, seed=2)
    X_EB = board_in_hand_design()
    normals = []
    for _ in range(40):
        X_WE = next(poses)
        assert np.all(X_WE[:3, 3] >= workspace[0]) and np.all(X_WE[:3, 3] <= workspace[1])
        X_CB = inverse(X_WC_TRUE) @ X_WE @ X_EB
        uv = project_points(BOARD.corners_B() @ X_CB[:3, :3].T + X_CB[:3, 3], K_640, np.zeros(5))
        assert np.all((uv > 0) & (uv < [639, 479]))
        normals.append(X_CB[:3, 2])
    tilts = np.rad2deg(np.arccos(np.clip(np.asarray(normals)[:, 2], -1, 1)))
    assert tilts.max() > 20.0  # spread in tilt, as the hand-eye solve needs


# -- the calibration file -------------------------------------------------------------------------------------


def _file_text() -> str:
    return dumps_calibration(calibration_file([calibrate_camera(CAMERA, synthetic_views(8))]))


def test_the_calibration_file_round_trips(tmp_path: Path) -> None:
    text = _file_text()
    path = write_calibration(tmp_path / "calibration.yaml", parse_calibration(yaml.safe_load(text)))
    loaded = load_calibration(path)
    assert dumps_calibration(loaded) == text
    (X_WC, K) = camera_poses(path)["left"]
    np.testing.assert_allclose(X_WC, X_WC_TRUE, atol=1e-9)
    np.testing.assert_array_equal(K, K_640)
    assert loaded.cameras["left"].residuals.heldout_px is not None
    with pytest.raises(FileExistsError, match="--force"):
        write_calibration(path, loaded)
    write_calibration(path, loaded, overwrite=True)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda c: c.update(K=[[615.0, 0.0, 319.5], [0.0, 615.0, 239.5]]), r"cameras\.left\.K: .*must be 3x3"),
        (lambda c: c.update(K=[[-1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]]), r"K: .*focal lengths"),
        (lambda c: c["X_WC"][0].__setitem__(0, 2.0), r"cameras\.left\.X_WC: .*rotation"),
        (lambda c: c["X_WC"].pop(), r"X_WC: .*4x4"),
        (lambda c: c.update(distortion=[0.1, 0.2]), r"distortion: .*got 2"),
        (lambda c: c.pop("residuals"), r"cameras\.left\.residuals: Field required"),
        (lambda c: c.update(date="yesterday"), r"cameras\.left\.date"),
        (lambda c: c.update(focal=600.0), r"cameras\.left\.focal: Extra inputs"),
    ],
)
def test_a_malformed_calibration_file_is_refused_naming_the_field(tmp_path: Path, change, message: str) -> None:
    data = yaml.safe_load(_file_text())
    change(data["cameras"]["left"])
    path = tmp_path / "calibration.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(CalibrationFileError, match=message) as refused:
        load_calibration(path)
    assert str(path) in str(refused.value)


def test_a_file_that_is_no_calibration_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "calibration.yaml"
    for text, message in [("[1, 2]", "expected a mapping"), ("cameras: {}", "cameras"), ("a: [", "not valid YAML")]:
        path.write_text(text)
        with pytest.raises(CalibrationFileError, match=message):
            load_calibration(path)
    with pytest.raises(CalibrationFileError, match="cannot read"):
        load_calibration(tmp_path / "missing.yaml")


# -- the board model and the rendered calibration -------------------------------------------------------------


def test_committed_board_files_are_what_the_generator_writes() -> None:
    """`charuco_board.obj`/`.mtl`/`_texture.png` are `make_textures.py`'s output (rerun it after changing BOARD)."""
    size, image, rects = charuco_plate()
    assert (MODELS_DIR / "charuco_board.obj").read_text() == box_obj(
        size, rects, image.size, "charuco_board.mtl", "charuco_board"
    )
    assert (MODELS_DIR / "charuco_board.mtl").read_text() == mtl("charuco_board", "charuco_board_texture.png")
    with Image.open(MODELS_DIR / "charuco_board_texture.png") as committed:
        np.testing.assert_array_equal(np.asarray(committed.convert("RGB")), np.asarray(image))


def test_the_board_is_on_the_hand_only_when_the_scenario_asks() -> None:
    plain = build_station(scenario_for_task("reach_t", render=False))
    assert plain.board is None and not plain.plant.HasModelInstanceNamed("charuco_board")
    station = build_station(scenario_for_task("reach_t", render=False, calibration_board=True))
    plant = station.plant
    context = plant.CreateDefaultContext()
    body, board = plant.GetFrameByName("body", station.wsg), plant.GetFrameByName("board", station.board)
    assert plant.CalcRelativeTransform(context, body, board).IsNearlyEqualTo(X_GB, 1e-12)
    grasp = plant.GetFrameByName("grasp", station.wsg)
    X_EB = plant.CalcRelativeTransform(context, grasp, board).GetAsMatrix4()
    np.testing.assert_allclose(board_in_hand_design(), X_EB, atol=1e-12)
    assert plant.num_positions() == plain.plant.num_positions()  # welded: the arm's state is unchanged


ONE_CAMERA = """
task: reach_t
cameras:
  - {name: front, eye_W: [1.25, 0.1, 0.55], target_W: [0.55, 0.0, 0.1], width: 640, height: 480}
"""


def test_rendered_calibration_finds_the_camera_within_2_mm_and_a_fifth_of_a_degree() -> None:
    rig = SimCalibrationRig(loads_scenario(ONE_CAMERA))
    (camera,) = rig.cameras()
    np.testing.assert_array_equal(camera.K, intrinsics(rig.scenario.cameras[0]))
    (result,) = calibrate_cameras(rig, ["front"], n_views=12, seed=0)
    mm, deg = pose_error(result.fit.X_WC, rig.true_X_WC("front"))
    assert mm <= 2.0 and deg <= 0.2, (mm, deg)
    board_mm, board_deg = pose_error(result.fit.X_EB, rig.true_X_EB())
    assert board_mm <= 2.0 and board_deg <= 0.2, (board_mm, board_deg)
    entry = result.calibration
    assert entry.views.train + entry.views.heldout == 12 and entry.views.heldout == 3
    assert entry.residuals.heldout_px is not None and entry.residuals.heldout_px < 1.0
    assert entry.residuals.heldout_mm is not None and entry.residuals.heldout_mm < 2.0
