"""Single-pose rotation arithmetic for the hot paths, on PyBullet's C math functions.

scipy's ``Rotation`` is the reference for batches; for one quaternion at a time it costs
~16 us a call, PyBullet's ``multiplyTransforms`` ~0.6 us, and these run for every sample at
every control step. Quaternions are [x, y, z, w].
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pybullet

_ZERO = (0.0, 0.0, 0.0)
_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def rotate(q: Sequence[float], v: Sequence[float]) -> np.ndarray:
    """R(q) v."""
    return np.asarray(pybullet.multiplyTransforms(_ZERO, q, v, _IDENTITY)[0])


def quat_mul(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """The rotation a * b (b first, then a)."""
    return np.asarray(pybullet.multiplyTransforms(_ZERO, a, _ZERO, b)[1])


def quat_from_rotvec(w: Sequence[float]) -> np.ndarray:
    """The rotation by |w| about w / |w| (identity for w = 0)."""
    angle = math.sqrt(float(w[0]) ** 2 + float(w[1]) ** 2 + float(w[2]) ** 2)
    if angle < 1e-15:
        return np.array(_IDENTITY)
    return np.asarray(pybullet.getQuaternionFromAxisAngle([float(c) / angle for c in w], angle))


def slerp(q0: Sequence[float], q1: Sequence[float], s: float) -> np.ndarray:
    return np.asarray(pybullet.getQuaternionSlerp(q0, q1, s))


def z_axis(q: Sequence[float]) -> np.ndarray:
    """The rotated +z axis (third column of R(q))."""
    m = pybullet.getMatrixFromQuaternion(q)
    return np.array([m[2], m[5], m[8]])


def angle_deg(a: Sequence[float], b: Sequence[float]) -> float:
    """Angle between two unit vectors (deg)."""
    d = float(np.dot(a, b))
    return math.degrees(math.acos(max(-1.0, min(1.0, d))))
