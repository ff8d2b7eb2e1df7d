"""The Franka Emika Panda's datasheet values, engine-free (the arm model, the motion planner and the
trajectory timing use them; the PyBullet arm is ``sim/panda.py``).

Joint position limits from the URDF, velocity 2.175 / 2.61 rad/s, acceleration
15 / 7.5 / 10 / 12.5 / 15 / 20 / 20 rad/s^2, jerk 7500 rad/s^3, torque 87 / 12 N m (Franka's
"Robot and interface specifications"; libfranka rejects commands that break them).
"""

from __future__ import annotations

import numpy as np

ARM_JOINTS: tuple[int, ...] = tuple(range(7))


class PandaLimits:
    """Joint limits of the Franka Emika Panda (datasheet; positions from the URDF)."""

    lower: np.ndarray = np.array([-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671])
    upper: np.ndarray = np.array([2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671])
    velocity: np.ndarray = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
    acceleration: np.ndarray = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
    jerk: np.ndarray = np.full(7, 7500.0)
    torque: np.ndarray = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])

    def within(self, q: np.ndarray, tol: float = 1e-6) -> bool:
        q = np.asarray(q)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))


LIMITS = PandaLimits()
#: Where the arm waits while the bed is scanned: folded up over its base, out of the camera's view.
PARK_Q = np.array([0.0, -1.3, 0.0, -2.8, 0.0, 1.6, 0.785])
