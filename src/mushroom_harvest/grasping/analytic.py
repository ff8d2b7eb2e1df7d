"""An analytic grasp detector: one top-down antipodal grasp across each detected cap.

For every detection the TCP goes on the cap's axis at the middle of its margin band (the vertical
rim where the fingers hold a button mushroom, ``planning.uproot.grip_height`` in bed terms:
``cap_height - margin / 2`` below the apex), the hand comes straight down and opens to the cap
diameter plus ``clearance_m`` each side. The fingers close across the cap, so the only free
choice is the yaw: of ``yaws`` candidates in [0, pi) the detector takes the one whose finger
and hand volumes (swept from above down to their grasp pose) keep the largest distance to the
fused point cloud, the target cap's own points excepted. That is the yaw furthest from the
neighbours, observed geometry rather than the detections alone, so a neighbour perception missed
still counts. Quality is the detection's score times the clearance up to ``full_clearance_m``
(0 when a finger would touch a neighbour).

Works on detections anywhere on the bed (not limited to VGN's cube).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import Config
from ..hand import FINGER_JOINT_Z_M, HAND_HALF_EXTENTS, TCP_OFFSET_M
from ..mushroom.geometry import margin_height
from ..perception.estimate import Detection
from ..perception.fusion import Fusion
from .grasp import Grasp, top_down_orientation

SWEEP_M = 0.2   # the finger volumes reach this far above their grasp pose (the approach from above)


def grip_point(d: Detection) -> np.ndarray:
    """Where the fingers hold a detected cap: its axis at the middle of the margin band."""
    return np.asarray(d.apex) - np.asarray(d.axis) * (d.cap_height - margin_height(d.cap_height) / 2.0)


def box_distance(points: np.ndarray, centre: np.ndarray, rot: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Distance of each point to an oriented box (0 inside); ``rot`` columns are the box axes."""
    local = (points - centre) @ rot
    out = np.maximum(np.abs(local) - half, 0.0)
    return np.linalg.norm(out, axis=1)


@dataclass
class AnalyticDetector:
    """Top-down antipodal grasps on detected caps, yaw chosen away from the neighbours."""

    cfg: Config
    clearance_m: float = 0.005
    yaws: int = 36
    full_clearance_m: float = 0.005
    neighbourhood_m: float = 0.12

    def hand_boxes(self, tcp: np.ndarray, yaw: float,
                   opening_m: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(centre, axes, half extents) of the two fingers and the hand for a top-down grasp,
        stretched ``SWEEP_M`` upwards to cover the approach."""
        g = self.cfg.gripper
        rot = Rotation.from_quat(top_down_orientation(yaw)).as_matrix()
        y, z = rot[:, 1], rot[:, 2]   # z: approach (down)
        boxes = []
        tip_below_tcp = FINGER_JOINT_Z_M + g.finger_length_m - TCP_OFFSET_M
        finger_len = g.finger_length_m + SWEEP_M
        for side in (1.0, -1.0):
            centre = tcp + side * y * (opening_m / 2.0 + g.finger_thickness_m / 2.0) + \
                z * (tip_below_tcp - finger_len / 2.0)
            half = np.array([g.finger_width_m / 2.0, g.finger_thickness_m / 2.0, finger_len / 2.0])
            boxes.append((centre, rot, half))
        hand_len = 2 * HAND_HALF_EXTENTS[2] + SWEEP_M
        hand_bottom = FINGER_JOINT_Z_M - TCP_OFFSET_M   # along z from the TCP (negative: above it)
        centre = tcp + z * (hand_bottom - hand_len / 2.0)
        boxes.append((centre, rot, np.array([HAND_HALF_EXTENTS[0], HAND_HALF_EXTENTS[1], hand_len / 2.0])))
        return boxes

    def grasp_for(self, d: Detection, cloud: np.ndarray) -> Grasp | None:
        g = self.cfg.gripper
        if d.cap_diameter > g.max_opening_m:
            return None
        tcp = grip_point(d)
        opening = float(min(g.max_opening_m, d.cap_diameter + 2.0 * self.clearance_m))
        # only points the swept volumes could reach: near in plan, and not below the finger tips
        # by more than the clearance that counts (the casing under the tips cannot be hit)
        tip_z = tcp[2] - (FINGER_JOINT_Z_M + g.finger_length_m - TCP_OFFSET_M)
        near = cloud[(np.linalg.norm(cloud[:, :2] - tcp[:2], axis=1) < self.neighbourhood_m) &
                     (cloud[:, 2] > tip_z - self.full_clearance_m)]
        # the target's own points: inside its cap cylinder (1 mm beyond the fitted radius)
        rel = near - np.asarray(d.apex)
        along = rel @ np.asarray(d.axis)
        radial = np.linalg.norm(rel - np.outer(along, d.axis), axis=1)
        others = near[(radial > d.cap_diameter / 2.0 + 0.001) | (along < -d.cap_height - 0.002)]
        yaws = np.arange(self.yaws) * np.pi / self.yaws
        if len(others) == 0:
            best_yaw, best_clear = 0.0, np.inf
        else:
            # the nearest point to any of the yaw's boxes, for every yaw at once
            clear = np.array([min(float(box_distance(others, c, r, h).min()) for c, r, h in
                                  self.hand_boxes(tcp, float(yaw), opening)) for yaw in yaws])
            k = int(np.argmax(clear))
            best_yaw, best_clear = float(yaws[k]), float(clear[k])
        quality = float(d.score) * float(np.clip(best_clear / self.full_clearance_m, 0.0, 1.0))
        return Grasp(tcp, top_down_orientation(best_yaw), opening, quality)

    def detect(self, fusion: Fusion, detections: Sequence[Detection]) -> list[Grasp]:
        """One grasp per detection (those too wide for the gripper give none), best first."""
        grasps = [gr for d in detections if (gr := self.grasp_for(d, fusion.points)) is not None]
        return sorted(grasps, key=lambda gr: -gr.quality)
