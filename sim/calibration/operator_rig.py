"""The real rig with the hand moved by the operator: `vmc calibrate cameras --robot lcm --operator-poses`.

Where the lab moves the arm itself (the viser app's teleop, `vmc robot jog`, the robot's own hand guiding), the rig
only listens: for each view it says where the hand should go (the pose `LcmCalibrationRig` would have driven to, the
board turned to the camera) and waits for the operator's Enter; it then waits for the measured hand to be still and
for an image the camera sent after that. It never sends the arm a command, so it cannot fight the program that does.
The pose a view uses is the measured one, wherever the operator put the hand: a view whose board the camera does not
see well is rejected as on the driven rig, and `s` skips a suggested pose.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from pydrake.lcm import DrakeLcm
from pydrake.math import RigidTransform, RollPitchYaw

from sim.calibration.image_feeds import ImageFeed
from sim.calibration.lcm_rig import LcmCalibrationRig, Settling, pose_distance, position_text
from sim.calibration.session import CameraToCalibrate
from sim.lcm.hand_kinematics import HandKinematics
from sim.lcm.iiwa_arm import IiwaArm
from sim.scenario import ControllerConfig


class OperatorPosedRig(LcmCalibrationRig):
    """A `CalibrationRig` whose hand poses the operator makes: `ask` shows a prompt and returns the answer (Enter:
    the hand is there; `s`: skip this pose). `suggestion` is the pose last asked for. Settling: the measured hand
    still over `settling.periods` control periods, within `settling.timeout_s` of the answer (else asked again)."""

    def __init__(
        self,
        lcm: DrakeLcm,
        arm: IiwaArm,
        images: ImageFeed,
        cameras: Sequence[CameraToCalibrate],
        ask: Callable[[str], str],
        controller: ControllerConfig | None = None,
        kinematics: HandKinematics | None = None,
        next_cycle: Callable[[], None] | None = None,
        settling: Settling = Settling(),
        say: Callable[[str], None] | None = None,
    ) -> None:
        super().__init__(lcm, arm, images, cameras, controller, kinematics, next_cycle, settling, say)
        self._ask = ask
        self.suggestion: RigidTransform | None = None

    def start(self) -> None:
        """Wait for the arm's status and an image of each camera (checked against the guess's size); nothing is
        commanded. TimeoutError, CameraFault or CalibrationError when not ready."""
        while self.arm.status is None:
            self._next_cycle()  # TimeoutError when no driver is heard
        self._images.settled()
        for name in self._cameras:
            self._fresh_image(name)
        self._say(f"arm and cameras ready: hand at {position_text(self.hand_pose())}; the rig commands nothing")

    def move_hand(self, X_WE: np.ndarray) -> np.ndarray | None:
        """Ask the operator to bring the hand to about X_WE; the measured hand pose once it is still, None when the
        operator skips the pose."""
        target = RigidTransform(np.asarray(X_WE, float))
        self.suggestion = target
        rpy = np.rad2deg(RollPitchYaw(target.rotation()).vector())
        prompt = (
            f"view {self.moves + 1}: move the hand to {position_text(target)}, roll {rpy[0]:.0f} pitch {rpy[1]:.0f} "
            f"yaw {rpy[2]:.0f} degrees (the board towards the camera); Enter when it is there, s to skip: "
        )
        while True:
            if self._ask(prompt).strip().lower() == "s":
                self._say(f"skipped {position_text(target)}")
                return None
            now = self._still_hand()
            if now is not None:
                break
            prompt = "the hand is still moving: Enter once it is still, s to skip: "
        self._images.settled()
        self.moves += 1
        off_mm, off_deg = pose_distance(now, target)
        off = f"{off_mm:.0f} mm, {off_deg:.1f} degrees off the suggestion"
        self._say(f"view {self.moves}: hand at {position_text(now)} ({off})")
        return np.asarray(now.GetAsMatrix4())

    def _still_hand(self) -> RigidTransform | None:
        """The measured hand pose once it has been still for `settling.periods` control periods; None when it is
        not within `settling.timeout_s`."""
        settle = self.settling
        before, still, since = self.hand_pose(), 0, self.arm.clock()
        while still < settle.periods:
            if self.arm.clock() - since > settle.timeout_s:
                return None
            for _ in range(self._cycles_per_step):
                self._next_cycle()
            self.arm.poll()
            now = self.hand_pose()
            moved_mm, turned_deg = pose_distance(before, now)
            still = still + 1 if moved_mm < settle.translation_mm and turned_deg < settle.rotation_deg else 0
            before = now
        return now

    def _keep_still(self) -> None:
        """Nothing is commanded: whatever moves the arm holds it."""
        self.arm.poll()
