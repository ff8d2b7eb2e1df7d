"""A rigid transform as a small value type, engine-free (both engines and the arm use it)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pose:
    """A rigid transform: position (m) and quaternion [x, y, z, w] (PyBullet's order)."""

    position: np.ndarray
    orientation: np.ndarray

    @staticmethod
    def of(position: Sequence[float], orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> Pose:
        return Pose(np.asarray(position, dtype=float), np.asarray(orientation, dtype=float))

    def as_tuple(self) -> tuple[list[float], list[float]]:
        return list(map(float, self.position)), list(map(float, self.orientation))
