"""The real arm and cameras as a calibration rig: the hand driven through the iiwa's LCM client, images from the
cameras' LCM channels or pyrealsense2 (`image_feeds`), intrinsics and rough camera poses from a guess file.

`move_hand` plans before anything moves: the straight line from the measured hand pose to the target, in steps of at
most the controller's per-step translation and rotation, each step's joints an IK solve (within the joint limits)
from the last. A target no IK reaches, one the line cannot reach without the arm flipping its configuration on the
way (a step that turns a joint more than `MAX_JOINT_STEP_DEG`: a singularity), or one with the arm stretched out or
near a joint's limit is skipped (None). The arm is then streamed through the steps, one per control period, by
`IiwaArm` (speed-limited joint commands, faults on a stale status), and held at the last until the measured hand
has stopped: it moved less than `Settling.translation_mm` and `Settling.rotation_deg` over each of the last
`Settling.periods` control periods. The differential IK that teleop goes through is not used here: at the edge of
the arm's reach, where a camera's views often are, it slows to a crawl at the elbow's singularity.

The pose `move_hand` returns is the forward kinematics of the measured joints in the station's hand frame E, which is
the gripper's `grasp` frame, the frame of the simulated rig's hand poses (`sim_rig.py`). `capture` keeps holding
until an image arrives that the camera sent after the arm had settled, never one buffered from before: the arm having
been still for `Settling.periods` control periods, such an image shows it still for any camera whose latency is less.
The gripper is not commanded: it keeps holding the board as its driver was last told to. Images are used as the
camera sends them, distorted, with the guess file's distortion: OpenCV's detector and PnP model the lens themselves.
The rig never knows the truth; the residuals on held-out views say how good the calibration is.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.lcm import DrakeLcm
from pydrake.math import RigidTransform

from sim.calibration.calibration_file import CalibrationFile, CalibrationFileError, parse_calibration
from sim.calibration.hand_eye import CalibrationError
from sim.calibration.image_feeds import ImageFeed
from sim.calibration.session import CameraToCalibrate
from sim.commands import ramp_point
from sim.lcm import driver_rules as rules
from sim.lcm.hand_kinematics import HandKinematics
from sim.lcm.iiwa_arm import IiwaArm
from sim.lcm.lcm_cameras import CameraFault
from sim.scenario import ControllerConfig
from sim.yaml_files import read_yaml

MAX_JOINT_STEP_DEG = 10.0  # between two steps of a planned line: more is the arm flipping its configuration
ELBOW = 3  # joint 4, straight at 0: the arm stretched out
ELBOW_BENT_DEG = 15.0
JOINT_RANGE_RAD = rules.JOINT_LIMITS_RAD - np.deg2rad(10.0)  # where a view's joints must be

# What a guess file may leave out: only a calibration knows them (the file's format requires them).
GUESS_PLACEHOLDERS = {
    "date": "1970-01-01T00:00:00Z",
    "views": {"train": 3, "heldout": 0},
    "residuals": {"train_px": 0.0},
}


def load_guess(path: str | Path) -> CalibrationFile:
    """A guess file: the calibration file's format (K, distortion, width, height, X_WC per camera serial), where the
    date, views and residuals may be left out; they are not used. CalibrationFileError naming the file and field."""
    path = Path(path)
    data = read_yaml(path, CalibrationFileError)
    cameras = data.get("cameras") if isinstance(data, dict) else None
    if isinstance(cameras, dict):
        for camera in cameras.values():
            if isinstance(camera, dict):
                for key, value in GUESS_PLACEHOLDERS.items():
                    camera.setdefault(key, value)
    return parse_calibration(data, str(path))


def cameras_to_calibrate(guess: CalibrationFile, names: Sequence[str] | None = None) -> list[CameraToCalibrate]:
    """The guess file's cameras `names` (default: all, in its order); KeyError naming those it has."""
    chosen = list(guess.cameras) if names is None else list(names)
    missing = [n for n in chosen if n not in guess.cameras]
    if missing:
        raise KeyError(f"unknown camera {', '.join(missing)}; the guess file has {', '.join(guess.cameras)}")
    cameras = [(name, guess.cameras[name]) for name in chosen]
    return [
        CameraToCalibrate(name, c.K_matrix(), c.distortion_vector(), (c.width, c.height), c.X_WC_matrix())
        for name, c in cameras
    ]


@dataclass(frozen=True)
class Settling:
    """When the arm counts as settled, and how long to wait for it and for an image (arm clock, seconds)."""

    translation_mm: float = 0.05  # the hand moved less than this over a control period...
    rotation_deg: float = 0.01  # ...and turned less than this...
    periods: int = 2  # ...for this many periods in a row
    timeout_s: float = 5.0  # after the last step was commanded
    frame_timeout_s: float = 2.0


class LcmCalibrationRig:
    """A `CalibrationRig` of the arm behind `arm` and the guess file's `cameras`, whose raw images `images` gives
    (`LcmImageFeed` on the same bus, or `RealSenseImageFeed`).

    `controller` gives the workspace box and the per-step limits of the planned lines; `next_cycle` waits for the
    arm's next status (default: take in LCM messages until one arrives; a test passes one that steps the simulated
    drivers); `say` hears what the rig does, one line at a time.
    """

    def __init__(
        self,
        lcm: DrakeLcm,
        arm: IiwaArm,
        images: ImageFeed,
        cameras: Sequence[CameraToCalibrate],
        controller: ControllerConfig | None = None,
        kinematics: HandKinematics | None = None,
        next_cycle: Callable[[], None] | None = None,
        settling: Settling = Settling(),
        say: Callable[[str], None] | None = None,
    ) -> None:
        self.lcm, self.arm, self._images = lcm, arm, images
        self._cameras = {c.name: c for c in cameras}
        control = controller or ControllerConfig()
        self.workspace_W = (np.asarray(control.workspace_min_W, float), np.asarray(control.workspace_max_W, float))
        self._step_m, self._step_rad = control.max_step_translation_m, np.deg2rad(control.max_step_rotation_deg)
        self._cycles_per_step = max(1, round(1.0 / control.control_rate_hz / rules.STATUS_PERIOD_S))
        self._kinematics = kinematics or HandKinematics()
        self._next_cycle = next_cycle or self.arm.wait_for_next_status
        self.settling = settling
        self._say = say or (lambda _line: None)
        self.moves = 0

    def cameras(self) -> list[CameraToCalibrate]:
        """The guess file's cameras: intrinsics as known, X_WC as guessed."""
        return list(self._cameras.values())

    def hand_pose(self) -> RigidTransform:
        """X_WE of the measured joints."""
        return self._kinematics.hand_pose(self.arm.measured)

    def start(self) -> None:
        """Wait for the arm's driver until the arm may be commanded, then for an image of each camera, checked
        against the size the guess gives: all before anything moves. TimeoutError, CameraFault or CalibrationError
        when not ready."""
        for _ in range(round(rules.STATUS_TIMEOUT_S / rules.STATUS_PERIOD_S)):
            self._next_cycle()
            if self.arm.hold() is not None:  # holds where it is once the driver takes commands
                break
        else:
            raise TimeoutError(f"the arm's driver takes no commands after {rules.STATUS_TIMEOUT_S:g} s of statuses")
        self._images.settled()
        for name in self._cameras:
            self._fresh_image(name)
        self._say(f"arm and cameras ready: hand at {position_text(self.hand_pose())}")

    # -- moving ----------------------------------------------------------------------------------------------
    def move_hand(self, X_WE: np.ndarray) -> np.ndarray | None:
        """Drive the hand to X_WE (4x4) on a straight line and wait until it is still; the measured hand pose there,
        None when the line or the target is out of the arm's comfortable reach (nothing moved then). TimeoutError
        when the arm does not settle, ArmFault when it faults."""
        target = RigidTransform(np.asarray(X_WE, float))
        path, why_not = self._plan(target)
        if path is None:
            self._say(f"skipped {position_text(target)}: {why_not}")
            return None
        for q in path:
            self._command(q, self._cycles_per_step)
        settle, q_last = self.settling, path[-1]
        before, still, since = self.hand_pose(), 0, self.arm.clock()
        while still < settle.periods:
            if self.arm.clock() - since > settle.timeout_s:
                raise TimeoutError(f"the arm did not settle at {position_text(target)} in {settle.timeout_s:g} s")
            self._command(q_last, self._cycles_per_step)
            now = self.hand_pose()
            moved_mm, turned_deg = pose_distance(before, now)
            arrived = self.arm.setpoint is not None and np.allclose(self.arm.setpoint, q_last, rtol=0.0, atol=1e-9)
            quiet = moved_mm < settle.translation_mm and turned_deg < settle.rotation_deg
            still = still + 1 if arrived and quiet else 0
            before = now
        self._images.settled()
        self.moves += 1
        off_mm, off_deg = pose_distance(now, target)
        off = f"{off_mm:.1f} mm, {off_deg:.2f} degrees off the target"
        self._say(f"move {self.moves}: hand at {position_text(now)} ({off})")
        return np.asarray(now.GetAsMatrix4())

    def _plan(self, target: RigidTransform) -> tuple[list[np.ndarray] | None, str]:
        """The joints of each step of the line to `target`, or None and why not."""
        q = self.arm.measured
        start = self._kinematics.hand_pose(q)
        distance_m = float(np.linalg.norm(target.translation() - start.translation()))
        angle_rad = start.rotation().InvertAndCompose(target.rotation()).ToAngleAxis().angle()
        n = max(1, math.ceil(distance_m / self._step_m), math.ceil(angle_rad / self._step_rad))
        path = []
        for i in range(1, n + 1):
            try:
                q_next = self._kinematics.joints_for(ramp_point(start, target, i / n), q)
            except ValueError:
                return None, "out of the arm's reach" if i == n else "the straight line there leaves the arm's reach"
            if np.max(np.abs(q_next - q)) > np.deg2rad(MAX_JOINT_STEP_DEG):
                return None, "the straight line there passes a singularity of the arm"
            path.append(q_next)
            q = q_next
        if abs(q[ELBOW]) < np.deg2rad(ELBOW_BENT_DEG) or np.any(np.abs(q) > JOINT_RANGE_RAD):
            return None, "the arm would be stretched out or near a joint's limit there"
        return path, ""

    def _command(self, q: np.ndarray, cycles: int) -> None:
        for _ in range(cycles):
            self._next_cycle()
            self.arm.command(q)

    def _keep_still(self) -> None:
        """While waiting for an image: hold the arm where it is."""
        self.arm.hold()

    # -- images ----------------------------------------------------------------------------------------------
    def capture(self, camera: str) -> np.ndarray:
        """The first RGB image (H, W, 3) uint8 from `camera` that arrived after the hand settled, the arm held
        still meanwhile."""
        if camera not in self._cameras:
            raise KeyError(f"unknown camera {camera}; the rig has {', '.join(self._cameras)}")
        return self._fresh_image(camera)

    def _fresh_image(self, name: str) -> np.ndarray:
        since = self.arm.clock()
        while (rgb := self._images.fresh(name)) is None:
            if self.arm.clock() - since > self.settling.frame_timeout_s:
                raise CameraFault(
                    f"no image from camera {name} in {self.settling.frame_timeout_s:g} s "
                    f"({self._images.source(name)}): is its driver running?"
                )
            self._next_cycle()
            self._keep_still()
        height, width = rgb.shape[:2]
        expected = self._cameras[name].size_px
        if (width, height) != expected:
            raise CalibrationError(
                f"camera {name} sends {width}x{height} images; the guess file says {expected[0]}x{expected[1]}: "
                "set the camera's resolution, or the guess's width, height and K"
            )
        return np.ascontiguousarray(rgb, dtype=np.uint8)


def pose_distance(X_a: RigidTransform, X_b: RigidTransform) -> tuple[float, float]:
    """How far apart two poses are: millimetres and degrees."""
    mm = 1000.0 * float(np.linalg.norm(X_b.translation() - X_a.translation()))
    return mm, float(np.rad2deg(X_a.rotation().InvertAndCompose(X_b.rotation()).ToAngleAxis().angle()))


def position_text(X: RigidTransform) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in X.translation()) + "] m"
