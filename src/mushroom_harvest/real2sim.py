"""Real2Sim (Algorithm 1 line 7): the planner's master scene built from perception's estimates only.

Each detection becomes a ``MushroomSpec`` with the detected apex, axis, cap diameter and cap
height. What a depth camera cannot see under the cap comes from priors, stated here: the stem
diameter is ``STEM_RATIO`` of the cap diameter (the middle of the generator's 0.30-0.38, clipped
to 10-20 mm), the stem reaches from the casing (the perceived bed's: a plane, or on a rough bed
the perceived surface, where the axis meets it) along the detected axis up to the cap's
underside, at least ``MIN_STEM_HEIGHT_M`` long, and the material is the configured (identified)
one: no true parameter of the real world is read. Under a cap sunk in a rough casing the scan sees
no casing at all: the perceived surface there is interpolated from around the cap and lies a few
millimetres above the true root, so the measured stem comes out short (1-3 mm short on generated
beds) and the least length, not the data, sets it. The target's rotation about its own axis is
set to the chosen grasp's yaw, so the planner's gripper closes across the cap the way the real one
will.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from .config import ConfigError
from .scene import Bed, MushroomSpec, Scene

STEM_RATIO = 0.34
STEM_DIAMETER_M = (0.010, 0.020)
#: the shortest stem a master mushroom gets (m): the default ``sim.stem_contact_gap_m``, where
#: the stem's contact shape starts, and the least visible stem of the generator's partly sunk caps
#: (``scene.MIN_SUNK_STEM_M``). It was 10 mm, which never bound on flat beds but put a sunk cap's
#: root 5-7 mm too deep in the master.
MIN_STEM_HEIGHT_M = 0.004
ROOT_ROUNDS = 4        # fixed-point rounds that put a root on a rough perceived casing


def orientation_with_yaw(axis: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Quaternion whose local +z is ``axis`` and whose extrinsic xyz Euler yaw is exactly ``yaw_rad``
    (the planner takes its grasp yaw from that angle): R = Rz(yaw) Ry(b) Rx(a)."""
    local = Rotation.from_euler("z", -yaw_rad).apply(axis / np.linalg.norm(axis))
    a = -np.arcsin(np.clip(local[1], -1.0, 1.0))
    b = np.arctan2(local[0], local[2])
    return Rotation.from_euler("xyz", [a, b, yaw_rad]).as_quat()


def hand_yaw(orientation: Sequence[float]) -> float:
    """Yaw of a hand orientation about world z, from its x axis (top_down's convention)."""
    x = Rotation.from_quat(orientation).apply([1.0, 0.0, 0.0])
    return float(np.arctan2(x[1], x[0]))


def spec_from_detection(index: int, apex: np.ndarray, axis: np.ndarray, cap_diameter: float, cap_height: float,
                        casing_height: float, yaw_rad: float = 0.0, bed: Bed | None = None) -> MushroomSpec:
    """The spec of one detection; its root where the axis meets the casing: the plane
    ``casing_height``, or ``bed``'s surface when it is not flat (a fixed point: the root's height
    read where the last root stood, exact on a plane, a few rounds on the gentle slopes of a casing)."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    if axis[2] < 0.3:
        raise ConfigError(f"detection {index}: its axis {np.round(axis, 3).tolist()} is too far from vertical "
                          "to stand on the casing")
    length = (float(apex[2]) - casing_height) / axis[2]       # casing plane to apex along the axis
    if bed is not None and not bed.casing.is_flat:
        for _ in range(ROOT_ROUNDS):
            root = np.asarray(apex, dtype=float) - axis * length
            length = (float(apex[2]) - float(bed.height_at(root[0], root[1]))) / axis[2]
    stem_height = max(length - cap_height, MIN_STEM_HEIGHT_M)
    base = np.asarray(apex) - axis * (stem_height + cap_height)
    stem = float(np.clip(STEM_RATIO * cap_diameter, *STEM_DIAMETER_M))
    return MushroomSpec(id=index, position=tuple(float(v) for v in base),
                        orientation=tuple(float(v) for v in orientation_with_yaw(axis, yaw_rad)),
                        cap_diameter=float(cap_diameter), cap_height=float(cap_height), stem_diameter=stem,
                        stem_height=float(stem_height))


def scene_from_detections(detections: Sequence, bed: Bed, target_index: int | None = None,
                          grasp_yaw_rad: float = 0.0) -> Scene:
    """The master scene: one spec per detection (ids = detection indices)."""
    specs = []
    for i, d in enumerate(detections):
        yaw = grasp_yaw_rad if i == target_index else 0.0
        specs.append(spec_from_detection(i, d.apex, d.axis, d.cap_diameter, d.cap_height, bed.casing_height, yaw,
                                         bed=bed))
    return Scene(bed=bed, mushrooms=tuple(specs))
