"""Automatic waypoint extraction from a planned gripper path.

The paper chose the waypoints by hand (the gripper pose when both fingers touch the cap, and the
pose at the moment of detachment) and names their automation as future work. Here: those two
poses are always kept, and between consecutive kept poses the fewest intermediate poses are added
(Ramer-Douglas-Peucker on the pose path, split at the worst point) so that interpolating straight
lines in position and slerp in orientation, uniformly in time, stays within ``tol_mm`` and
``tol_deg`` of every planned pose.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


@dataclass(frozen=True)
class Waypoint:
    t: float
    position: tuple[float, float, float]          # TCP, world frame (m)
    orientation: tuple[float, float, float, float]  # hand, [x, y, z, w]
    label: str

    def as_dict(self) -> dict[str, object]:
        return {"t": self.t, "position": list(self.position), "orientation": list(self.orientation),
                "label": self.label}


def _deviation(t: np.ndarray, pos: np.ndarray, rot: Rotation, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and angle (rad) errors of the poses between i and j against their interpolation."""
    s = (t[i:j + 1] - t[i]) / max(t[j] - t[i], 1e-12)
    lin = pos[i] + s[:, None] * (pos[j] - pos[i])
    slerp = Slerp([0.0, 1.0], Rotation.concatenate([rot[i], rot[j]]))
    ang = (slerp(s).inv() * rot[i:j + 1]).magnitude()
    return np.linalg.norm(pos[i:j + 1] - lin, axis=1), ang


def extract_waypoints(t: np.ndarray, positions: np.ndarray, quats: np.ndarray, keep: dict[int, str],
                      tol_mm: float = 2.0, tol_deg: float = 2.0) -> list[Waypoint]:
    """Waypoints of the path (t_k, p_k, q_k): the indices in ``keep`` (index -> label) always,
    plus the fewest others within the tolerances."""
    t, positions = np.asarray(t, dtype=float), np.asarray(positions, dtype=float)
    rot = Rotation.from_quat(quats)
    n = len(t)
    anchors = sorted({0, n - 1, *keep})
    chosen = set(anchors)
    tol_m, tol_rad = tol_mm / 1000.0, np.radians(tol_deg)
    stack = list(itertools.pairwise(anchors))
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        dp, da = _deviation(t, positions, rot, i, j)
        score = np.maximum(dp / tol_m, da / tol_rad)
        k = int(np.argmax(score))
        if score[k] > 1.0:
            chosen.add(i + k)
            stack += [(i, i + k), (i + k, j)]
    labels = {0: "start", n - 1: "end", **keep}
    out = []
    for k in sorted(chosen):
        out.append(Waypoint(float(t[k]), tuple(float(v) for v in positions[k]),
                            tuple(float(v) for v in quats[k]), labels.get(k, "via")))
    return out


def max_deviation(t: np.ndarray, positions: np.ndarray, quats: np.ndarray,
                  waypoints: list[Waypoint]) -> tuple[float, float]:
    """Worst position (mm) and angle (deg) error of the path against its waypoint interpolation."""
    idx = [int(np.argmin(np.abs(np.asarray(t) - w.t))) for w in waypoints]
    rot = Rotation.from_quat(quats)
    worst_p, worst_a = 0.0, 0.0
    for i, j in itertools.pairwise(idx):
        if j <= i:
            continue
        dp, da = _deviation(np.asarray(t), np.asarray(positions), rot, i, j)
        worst_p, worst_a = max(worst_p, float(dp.max()) * 1e3), max(worst_a, float(np.degrees(da.max())))
    return worst_p, worst_a
