"""What Drake's iiwa LCM driver does, as facts a client and the simulated driver share.

From drake-iiwa-driver's `kuka_driver.cc`: status every 5 ms on `IIWA_STATUS`; commands on `IIWA_COMMAND`, of which
only the newest counts; a command within 0.25 s of the first status aborts the driver (a controller left running
from before the driver started); without a command it holds the position it had when commanding began; commanded
positions are clamped 1 degree inside the joint limits; an external torque beyond 60 Nm (scaled per joint) stops it.

From drake-schunk-driver's `schunk_driver.cc` and `position_force_control.cc`: every 50 ms the WSG driver takes the
newest `lcmt_schunk_wsg_command` on `SCHUNK_WSG_COMMAND` and publishes `lcmt_schunk_wsg_status` on
`SCHUNK_WSG_STATUS`; it clamps the target to the stroke and the force to the gripper's (the absolute value of the
commanded force), and moves the fingers at the gripper's full speed. Before any command it holds a zeroed one
(0 mm, 0 N): a client sends the width it wants first.
"""

from __future__ import annotations

import numpy as np

DEFAULT_LCM_URL = "udpm://239.255.76.67:7667?ttl=0"  # Drake's default, multicast that never leaves the host
STATUS_CHANNEL = "IIWA_STATUS"
COMMAND_CHANNEL = "IIWA_COMMAND"
STATUS_PERIOD_S = 0.005
STATUS_TIMEOUT_S = 1.0  # a client waiting this long for a status takes the driver to be gone
START_COMMAND_GUARD_S = 0.25
JOINT_LIMIT_MARGIN_RAD = np.deg2rad(1.0)
# Joint position limits (+/- from centre) and velocity limits of the LBR iiwa 14 (the project's model has the same).
JOINT_LIMITS_RAD = np.deg2rad([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0])
JOINT_VELOCITY_LIMITS_RAD_S = np.deg2rad([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])
EXTERNAL_TORQUE_LIMITS_NM = 60.0 * np.array([1.0, 1.0, 1.0, 0.5, 0.2, 0.2, 0.1])
JOINTS = 7

WSG_STATUS_CHANNEL = "SCHUNK_WSG_STATUS"
WSG_COMMAND_CHANNEL = "SCHUNK_WSG_COMMAND"
WSG_PERIOD_S = 0.05  # the driver's loop: more than 20 commands a second are never taken
WSG_STROKE_MM = 110.0  # WSG 50
WSG_MAX_FORCE_N = 80.0  # WSG 50 nominal grip force
WSG_SPEED_MM_S = 420.0  # WSG 50 maximum finger speed (the driver always moves at it)


def channel(base: str, suffix: str = "") -> str:
    """A channel name with the setup's suffix (several arms on one LCM bus: `IIWA_STATUS_LEFT`)."""
    return base + suffix


def clamp_to_limits(q: np.ndarray) -> np.ndarray:
    """`q` 1 degree inside the joint limits, as the driver clamps what it is commanded."""
    bound = JOINT_LIMITS_RAD - JOINT_LIMIT_MARGIN_RAD
    return np.clip(np.asarray(q, float), -bound, bound)
