"""The grasp as a value (world frame), shared by the detectors, the trials and target selection."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ..hand import TCP_OFFSET_M
from ..sim.bullet import Pose


@dataclass(frozen=True)
class Grasp:
    """A parallel-jaw grasp in the world frame.

    ``orientation`` is the hand frame's quaternion [x, y, z, w] in the convention of
    ``sim/gripper.py``'s flange: +z is the approach direction, the fingers close along y. The
    position is the TCP (the middle between the finger pads), ``TCP_OFFSET_M`` along +z from the
    flange. ``width`` is the opening to command before closing (m)."""

    position: np.ndarray      # (3,) TCP, m
    orientation: np.ndarray   # (4,) x, y, z, w
    width: float              # m
    quality: float            # in [0, 1]

    def to_dict(self) -> dict[str, object]:
        return {"position": [round(float(v), 6) for v in self.position],
                "orientation": [round(float(v), 6) for v in self.orientation],
                "width": round(float(self.width), 6), "quality": round(float(self.quality), 4)}

    @staticmethod
    def from_dict(data: dict[str, Any]) -> Grasp:
        return Grasp(np.asarray(data["position"], dtype=float), np.asarray(data["orientation"], dtype=float),
                     float(data["width"]), float(data["quality"]))

    @property
    def approach(self) -> np.ndarray:
        """Unit approach direction (the hand's +z) in the world frame."""
        return Rotation.from_quat(self.orientation).apply([0.0, 0.0, 1.0])

    @property
    def closing_axis(self) -> np.ndarray:
        """Unit direction the fingers close along (the hand's y) in the world frame."""
        return Rotation.from_quat(self.orientation).apply([0.0, 1.0, 0.0])

    def flange(self) -> Pose:
        """The flange pose that puts the TCP at ``position`` (what ``BedSim.add_gripper`` takes)."""
        return Pose(np.asarray(self.position, dtype=float) - TCP_OFFSET_M * self.approach,
                    np.asarray(self.orientation, dtype=float))


def frame_from_approach(approach: np.ndarray, yaw_rad: float = 0.0) -> Rotation:
    """VGN's grasp frame: z along ``approach``, x as close to world x as z allows (world y when
    the approach is along x), then rotated by ``yaw_rad`` about z."""
    z = np.asarray(approach, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0])
    if abs(float(x @ z)) > 1.0 - 1e-4:
        x = np.array([0.0, 1.0, 0.0])
    y = np.cross(z, x)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return Rotation.from_matrix(np.column_stack([x, y, z])) * Rotation.from_euler("z", yaw_rad)


def top_down_orientation(yaw_rad: float) -> np.ndarray:
    """The hand's quaternion for a vertical grasp (approach world -z), fingers closing along
    world y rotated by ``yaw_rad`` (``sim.gripper.top_down``'s orientation)."""
    return (Rotation.from_euler("z", yaw_rad) * Rotation.from_euler("x", np.pi)).as_quat()
