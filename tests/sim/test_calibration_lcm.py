"""Calibrating a real rig's cameras over LCM, against the simulated arm, gripper and camera drivers in this process
(`memq://`): from a guess file a few centimetres and degrees off, the rig drives the hand through the iiwa's LCM
client, waits for it to settle and for an image sent after that, and finds the camera as well as the simulated rig
does."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from pydrake.math import RigidTransform, RollPitchYaw

from sim.calibration.board import BOARD
from sim.calibration.calibration_file import CalibrationFileError
from sim.calibration.detection import BoardDetector, project_points
from sim.calibration.hand_eye import CalibrationError, inverse
from sim.calibration.image_feeds import LcmImageFeed, RealSenseImageFeed
from sim.calibration.lcm_rig import LcmCalibrationRig, cameras_to_calibrate, load_guess
from sim.calibration.operator_rig import OperatorPosedRig
from sim.calibration.poses import board_in_hand_design, hand_pose_candidates
from sim.calibration.session import CameraResult, CameraToCalibrate, calibrate_cameras, pose_error
from sim.lcm import driver_rules as rules
from sim.lcm.hand_kinematics import HandKinematics
from sim.lcm.iiwa_arm import IiwaArm
from sim.lcm.image_messages import camera_channel
from sim.lcm.lcm_cameras import LcmCameras
from sim.scenario import loads_scenario
from sim.simulation import CameraFrame
from tests.lcm_rig import Rig, calibration_of

# The rendered calibration's camera (tests/sim/test_calibration.py), the board on the hand. 640 x 480 and 8 views:
# in the simulated rig 8 views gave X_WC within 0.6 mm and 0.06 degrees over four seeds (480 x 360: up to 1.6 mm).
ONE_CAMERA = """
task: reach_t
calibration_board: true
cameras:
  - {name: front, eye_W: [1.25, 0.1, 0.55], target_W: [0.55, 0.0, 0.1], width: 640, height: 480}
"""
VIEWS = 8
OPERATOR_OFF = RigidTransform(RollPitchYaw(np.deg2rad([-2.0, 3.0, 1.0])), [0.012, -0.008, 0.01])  # in the hand frame
GUESS_OFF = RigidTransform(RollPitchYaw(np.deg2rad([2.0, -1.5, 2.5])), [0.03, -0.02, 0.025])  # in the camera frame


def write_guess(path: Path, X_WC: np.ndarray, K: np.ndarray, size: tuple[int, int] = (640, 480)) -> Path:
    """A guess file as one is written by hand: intrinsics, size, a pose; no date, views or residuals."""
    camera = {"width": size[0], "height": size[1], "K": K.tolist(), "distortion": [0.0] * 5, "X_WC": X_WC.tolist()}
    path.write_text(yaml.safe_dump({"cameras": {"front": camera}}))
    return path


class Shutter:
    """A calibration rig, with the simulated cameras publishing only while it waits for an image: renders are
    what the test pays for, and an image buffered from before a move is then one of the hand somewhere else."""

    def __init__(self, rig: LcmCalibrationRig, drivers: Rig) -> None:  # or an OperatorPosedRig
        self.rig, self.drivers = rig, drivers
        self.workspace_W = rig.workspace_W
        drivers.cameras_on = False

    @contextmanager
    def open(self) -> Iterator[None]:
        self.drivers.cameras_on = True
        try:
            yield
        finally:
            self.drivers.cameras_on = False

    def cameras(self) -> list[CameraToCalibrate]:
        return self.rig.cameras()

    def move_hand(self, X_WE: np.ndarray) -> np.ndarray | None:
        return self.rig.move_hand(X_WE)

    def capture(self, camera: str) -> np.ndarray:
        with self.open():
            return self.rig.capture(camera)


@dataclass
class Calibrated:
    drivers: Rig
    rig: LcmCalibrationRig
    images: LcmImageFeed
    shutter: Shutter
    kinematics: HandKinematics
    X_WC_true: np.ndarray
    K: np.ndarray
    X_WC_guess: np.ndarray
    result: CameraResult
    said: list[str]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> Calibrated:
    """One calibration of `front` from a guess 4 cm and 3.5 degrees off, through the arm's LCM client."""
    scenario = loads_scenario(ONE_CAMERA)
    drivers = Rig(scenario)
    drivers.cameras_on = False
    truth = calibration_of(scenario).cameras["front"]
    X_WC_true, K = truth.X_WC_matrix(), truth.K_matrix()
    X_WC_guess = X_WC_true @ GUESS_OFF.GetAsMatrix4()
    guess = load_guess(write_guess(tmp_path_factory.mktemp("rig") / "guess.yaml", X_WC_guess, K))
    # Images never go stale by age here: an image buffered from before a move must be refused by the rig itself.
    images = LcmImageFeed(
        drivers.lcm, LcmCameras(drivers.lcm, ["front"], max_age_s=60.0, clock=drivers.clock), ["front"]
    )
    arm = IiwaArm(drivers.lcm, clock=drivers.clock)
    said: list[str] = []
    kinematics = HandKinematics()
    rig = LcmCalibrationRig(
        drivers.lcm, arm, images, cameras_to_calibrate(guess), scenario.controller, kinematics, drivers.next_cycle,
        say=said.append,
    )  # fmt: skip
    shutter = Shutter(rig, drivers)
    for _ in range(round(0.4 / rules.STATUS_PERIOD_S)):  # the drivers' first statuses, past the start guard
        drivers.next_cycle()
    with shutter.open():
        rig.start()
    (result,) = calibrate_cameras(shutter, ["front"], n_views=VIEWS, seed=0)
    return Calibrated(drivers, rig, images, shutter, kinematics, X_WC_true, K, X_WC_guess, result, said)


def test_a_guess_file_needs_only_what_is_known_before_calibrating(tmp_path: Path) -> None:
    K = np.array([[615.0, 0.0, 319.5], [0.0, 615.0, 239.5], [0.0, 0.0, 1.0]])
    path = write_guess(tmp_path / "guess.yaml", np.eye(4), K)
    (camera,) = cameras_to_calibrate(load_guess(path))
    assert camera.name == "front" and camera.size_px == (640, 480)
    np.testing.assert_array_equal(camera.K, K)
    np.testing.assert_array_equal(camera.X_WC_guess, np.eye(4))
    np.testing.assert_array_equal(camera.distortion, np.zeros(5))
    with pytest.raises(KeyError, match="unknown camera top; the guess file has front"):
        cameras_to_calibrate(load_guess(path), ["top"])
    path.write_text(path.read_text().replace("615.0", "-615.0", 1))
    with pytest.raises(CalibrationFileError, match=r"guess\.yaml: cameras\.front\.K: .*focal lengths"):
        load_guess(path)


def test_the_camera_is_found_within_2_mm_and_a_fifth_of_a_degree_from_a_guess_centimetres_off(
    calibrated: Calibrated,
) -> None:
    guess_mm, guess_deg = pose_error(calibrated.X_WC_guess, calibrated.X_WC_true)
    assert guess_mm > 40.0 and guess_deg > 3.0
    fit = calibrated.result.fit
    mm, deg = pose_error(fit.X_WC, calibrated.X_WC_true)
    assert mm <= 2.0 and deg <= 0.2, (mm, deg)
    # The board's true place in the gripper's grasp frame: the hand poses the rig measures are that frame's.
    board_mm, board_deg = pose_error(fit.X_EB, board_in_hand_design())
    assert board_mm <= 2.0 and board_deg <= 0.2, (board_mm, board_deg)
    entry = calibrated.result.calibration
    assert entry.views.train + entry.views.heldout == VIEWS and entry.views.heldout == 2
    assert entry.residuals.heldout_px is not None and entry.residuals.heldout_px < 1.0
    driver = calibrated.drivers.arm_driver
    assert driver is not None and driver.aborted is None  # nothing the driver refused
    assert sum(line.startswith("move ") for line in calibrated.said) >= VIEWS


def test_an_image_is_one_sent_after_the_hand_settled_never_one_from_before(calibrated: Calibrated) -> None:
    rig, shutter = calibrated.rig, calibrated.shutter
    before = rig.hand_pose()
    poses = hand_pose_candidates(calibrated.X_WC_guess, calibrated.K, (640, 480), rig.workspace_W, seed=7)
    X_WE = next(X for X in (rig.move_hand(target) for target in poses) if X is not None)  # no image meanwhile
    assert np.linalg.norm(X_WE[:3, 3] - before.translation()) > 0.02
    with shutter.open():
        image = rig.capture("front")
    view = BoardDetector().detect(image)
    assert view is not None
    X_CB = inverse(calibrated.X_WC_true) @ X_WE @ board_in_hand_design()
    uv = project_points(BOARD.corners_B(view.ids) @ X_CB[:3, :3].T + X_CB[:3, 3], calibrated.K, np.zeros(5))
    assert np.max(np.linalg.norm(view.uv - uv, axis=1)) < 1.0  # the board where the hand is now


def test_an_unreachable_pose_is_skipped_without_moving(calibrated: Calibrated) -> None:
    rig = calibrated.rig
    q = rig.arm.measured
    far = np.eye(4)
    far[:3, 3] = [1.6, 0.0, 0.3]
    assert rig.move_hand(far) is None
    np.testing.assert_array_equal(rig.arm.measured, q)
    assert calibrated.said[-1].startswith("skipped [1.600, 0.000, 0.300] m: ")


def test_a_camera_sending_another_size_than_its_guess_is_refused_before_the_arm_moves(
    calibrated: Calibrated, tmp_path: Path
) -> None:
    half_K = np.diag([0.5, 0.5, 1.0]) @ calibrated.K
    guess = load_guess(write_guess(tmp_path / "guess.yaml", calibrated.X_WC_guess, half_K, (320, 240)))
    first = calibrated.rig
    rig = LcmCalibrationRig(
        first.lcm, first.arm, calibrated.images, cameras_to_calibrate(guess), None, calibrated.kinematics,
        calibrated.drivers.next_cycle,
    )  # fmt: skip
    q = rig.arm.measured
    calibrated.drivers.cameras_on = True
    try:
        with pytest.raises(CalibrationError, match="camera front sends 640x480 images; the guess file says 320x240"):
            rig.start()
    finally:
        calibrated.drivers.cameras_on = False
    np.testing.assert_allclose(rig.arm.measured, q, atol=1e-6)  # held where it was


def test_with_the_operator_moving_the_hand_the_rig_commands_nothing_and_finds_the_camera(
    calibrated: Calibrated,
) -> None:
    """The operator's teleop here is the driven rig on its own arm client, putting the hand a centimetre and a few
    degrees off each suggested pose; the second suggestion is skipped."""
    teleop, drivers = calibrated.rig, calibrated.drivers
    listener = IiwaArm(drivers.lcm, clock=drivers.clock)
    prompts: list[str] = []
    said: list[str] = []

    def operator(prompt: str) -> str:
        prompts.append(prompt)
        assert posed.suggestion is not None
        if len(prompts) == 2:
            return "s"
        reached = teleop.move_hand(posed.suggestion.GetAsMatrix4() @ OPERATOR_OFF.GetAsMatrix4())
        return "" if reached is not None else "s"

    posed = OperatorPosedRig(
        drivers.lcm, listener, calibrated.images, teleop.cameras(), operator, None, calibrated.kinematics,
        drivers.next_cycle, say=said.append,
    )  # fmt: skip
    shutter = Shutter(posed, drivers)
    with shutter.open():
        posed.start()
    (result,) = calibrate_cameras(shutter, ["front"], n_views=VIEWS, seed=3)
    mm, deg = pose_error(result.fit.X_WC, calibrated.X_WC_true)
    assert mm <= 2.0 and deg <= 0.2, (mm, deg)
    assert listener.setpoint is None  # it never sent the arm a command
    assert prompts[0].startswith("view 1: move the hand to [") and "Enter when it is there, s to skip" in prompts[0]
    assert any(line.startswith("skipped [") for line in said)
    views = [line for line in said if line.startswith("view ")]
    assert len(views) >= VIEWS and all("off the suggestion" in line for line in views)
    assert result.calibration.views.train + result.calibration.views.heldout == VIEWS


class TimedFrames:
    """pyrealsense2's side of `RealSenseImageFeed` played by the simulated camera: each image once, with the time it
    was taken (here: when it arrived, on the rig's clock)."""

    def __init__(self, drivers: Rig, name: str) -> None:
        self._images = LcmCameras(drivers.lcm, [name], max_age_s=60.0, clock=drivers.clock)
        self._clock = drivers.clock
        self._arrived = self._taken = 0
        self._at = 0.0
        drivers.lcm.Subscribe(camera_channel(name), self._stamp)

    def _stamp(self, _data: bytes) -> None:
        self._arrived += 1
        self._at = self._clock()

    def poll(self, serial: str) -> tuple[CameraFrame, float] | None:
        if self._taken == self._arrived:
            return None
        self._taken = self._arrived
        return self._images()[serial], self._at


def test_cameras_read_through_pyrealsense2_are_calibrated_from_frames_taken_after_the_hand_settled(
    calibrated: Calibrated,
) -> None:
    drivers = calibrated.drivers
    feed = RealSenseImageFeed({"front": TimedFrames(drivers, "front")}, clock=drivers.clock)
    rig = LcmCalibrationRig(
        drivers.lcm, IiwaArm(drivers.lcm, clock=drivers.clock), feed, calibrated.rig.cameras(), None,
        calibrated.kinematics, drivers.next_cycle,
    )  # fmt: skip
    shutter = Shutter(rig, drivers)
    with shutter.open():
        rig.start()
    (result,) = calibrate_cameras(shutter, ["front"], n_views=VIEWS, seed=5)
    mm, deg = pose_error(result.fit.X_WC, calibrated.X_WC_true)
    assert mm <= 2.0 and deg <= 0.2, (mm, deg)
    assert result.calibration.residuals.heldout_px is not None and result.calibration.residuals.heldout_px < 1.0
