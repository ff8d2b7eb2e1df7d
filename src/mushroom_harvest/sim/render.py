"""Headless rendering of a BedSim for videos and figures (PyBullet's TinyRenderer)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pybullet

from .bullet import World


class OrbitCamera:
    """A camera looking at ``target`` from ``distance`` at the given yaw and pitch (degrees)."""

    def __init__(self, target: Sequence[float], distance: float = 0.25, yaw_deg: float = 35.0,
                 pitch_deg: float = -25.0, width: int = 480, height: int = 360, fov_deg: float = 50.0) -> None:
        self.width, self.height = width, height
        self.view = pybullet.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=list(target), distance=distance, yaw=yaw_deg, pitch=pitch_deg, roll=0.0,
            upAxisIndex=2)
        self.projection = pybullet.computeProjectionMatrixFOV(fov=fov_deg, aspect=width / height,
                                                              nearVal=0.01, farVal=2.0)

    def rgb(self, world: World) -> np.ndarray:
        rgb, _, _ = world.render(self.width, self.height, self.view, self.projection)
        return rgb
