"""The Franka hand's geometry and frames, engine-free (both engines build the same hand from it).

Frames. The hand's base frame is the *flange*: +z points along the approach direction (from the
flange towards the finger tips), the fingers close along the hand's y axis. The tool centre point
(TCP, the middle between the finger pads) lies ``TCP_OFFSET_M`` along +z, as on the Panda
(0.1034 m). A top-down grasp therefore has the flange's +z pointing along world -z.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .pose import Pose

TCP_OFFSET_M = 0.1034        # flange to the middle of the finger pads (Franka Panda)
FINGER_JOINT_Z_M = 0.0584    # flange to the finger joints (Franka hand)
HAND_HALF_EXTENTS = (0.02, 0.1, 0.025)  # hand body: 4 x 20 x 5 cm around its centre


def top_down(position_tcp: np.ndarray, yaw_rad: float = 0.0) -> Pose:
    """Flange pose for a vertical grasp with the TCP at ``position_tcp`` (fingers along world y
    rotated by ``yaw_rad``)."""
    rot = Rotation.from_euler("z", yaw_rad) * Rotation.from_euler("x", np.pi)
    flange = np.asarray(position_tcp) - rot.apply([0.0, 0.0, TCP_OFFSET_M])
    return Pose(flange, rot.as_quat())


def z_axis(q: np.ndarray) -> np.ndarray:
    """The rotated z axis of quaternions [x, y, z, w] (..., 4), batched: the third column of the
    rotation matrix (no scipy ``Rotation`` object: ~16 us each, and this runs every control step
    of every rollout)."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack([2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)], axis=-1)


def tcp_of(flange: Pose) -> np.ndarray:
    """The TCP of a flange pose."""
    return flange.position + TCP_OFFSET_M * z_axis(flange.orientation)
