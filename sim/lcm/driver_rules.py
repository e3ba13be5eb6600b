"""What Drake's iiwa LCM driver does, as facts a client and the simulated driver share.

From drake-iiwa-driver's `kuka_driver.cc`: status every 5 ms on `IIWA_STATUS`; commands on `IIWA_COMMAND`, of which
only the newest counts; a command within 0.25 s of the first status aborts the driver (a controller left running
from before the driver started); without a command it holds the position it had when commanding began; commanded
positions are clamped 1 degree inside the joint limits; an external torque beyond 60 Nm (scaled per joint) stops it.
"""

from __future__ import annotations

import numpy as np

DEFAULT_LCM_URL = "udpm://239.255.76.67:7667?ttl=0"  # Drake's default, multicast that never leaves the host
STATUS_CHANNEL = "IIWA_STATUS"
COMMAND_CHANNEL = "IIWA_COMMAND"
STATUS_PERIOD_S = 0.005
START_COMMAND_GUARD_S = 0.25
JOINT_LIMIT_MARGIN_RAD = np.deg2rad(1.0)
# Joint position limits (+/- from centre) and velocity limits of the LBR iiwa 14 (the project's model has the same).
JOINT_LIMITS_RAD = np.deg2rad([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0])
JOINT_VELOCITY_LIMITS_RAD_S = np.deg2rad([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])
EXTERNAL_TORQUE_LIMITS_NM = 60.0 * np.array([1.0, 1.0, 1.0, 0.5, 0.2, 0.2, 0.1])
JOINTS = 7


def channel(base: str, suffix: str = "") -> str:
    """A channel name with the setup's suffix (several arms on one LCM bus: `IIWA_STATUS_LEFT`)."""
    return base + suffix


def clamp_to_limits(q: np.ndarray) -> np.ndarray:
    """`q` 1 degree inside the joint limits, as the driver clamps what it is commanded."""
    bound = JOINT_LIMITS_RAD - JOINT_LIMIT_MARGIN_RAD
    return np.clip(np.asarray(q, float), -bound, bound)
