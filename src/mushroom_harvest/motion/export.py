"""A pick's timed trajectory as a file a robot stack can run: ``pick_NN/trajectory.json``.

Format 1 (every number SI: rad, rad/s, rad/s^2, N, m, s)::

    {"format": 1,
     "joint_names": ["panda_joint1", ..., "panda_joint7"],
     "sample_dt_s": 0.001,
     "limits": {"position_lower_rad", "position_upper_rad", "velocity_rad_s", "acceleration_rad_s2",
                "jerk_rad_s3"},                      # the Panda's datasheet values, 7 each
     "gripper": {"max_opening_m", "f_safe_N", "grasp_speed_m_s"},   # the last: absent in older files
     "segments": [{"name", "t_s": [n], "q_rad": [n][7], "qd_rad_s": [n][7], "qdd_rad_s2": [n][7],
                   "grip_N": [n] or null, "open_to_m": float or null, "hold_s": float,
                   "notes": {...}}, ...],           # the uproot's: time_stretch, blend_s, blend_offset_mm
     "uproot_waypoints": [{"t_s", "position_m": [3], "orientation_xyzw": [4]}, ...],
     "target": {"apex_m": [3], "cap_diameter_m", "opening_m"}}   # the mushroom as perceived

Segments run one after another; each one's ``t_s`` starts at 0 and steps by ``sample_dt_s``; each
starts and ends at rest and the next starts where it ended. ``open_to_m``: open the hand to this
width at the segment's start; ``grip_N``: the total squeeze (both fingers) at each sample, null:
the hand stays as it is; ``hold_s``: wait this long at the end holding position. The uproot's
Cartesian waypoints (TCP position, hand orientation, at the plan's times from the uproot's start)
are there for a stack that re-times the uproot itself: the open-loop uproot's joint samples follow
them with their corners blended (``notes.blend_s``, lagging them by half of it, ``blend_offset_mm``
off their polyline) and stretched in time by ``notes.time_stretch``; a closed-loop uproot re-planned
as it went, so its file has none (its samples are what ran).
``gripper.grasp_speed_m_s``: the fingers' speed when the hand closes on a cap
(``harvest.grasp_speed_m_s``; the close's hold is timed for it), which the robot adapter sends.
``target``: the perceived mushroom the pick is for (its cap's width is where the fingers meet it,
for a hand that can only be told a width) and the hand's opening before it closes.

Positions are written to 1e-10 rad: finite differences of the samples at 1 kHz (the limit check a
robot stack runs) then read the jerk to within ~1 rad/s^3 of the motion's own (7500 allowed).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..panda import LIMITS
from ..planning.waypoints import Waypoint
from .trajectory import SAMPLE_DT_S, Segment

FORMAT = 1
JOINT_NAMES: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
DECIMALS = 10


def _rows(x: np.ndarray) -> list[Any]:
    return np.round(np.asarray(x, dtype=float), DECIMALS).tolist()


def merge_periods(segments: Sequence[Segment]) -> list[Segment]:
    """Consecutive segments of one name (a closed-loop uproot's control periods) as one segment."""
    out: list[Segment] = []
    for seg in segments:
        prev = out[-1] if out else None
        if prev is not None and prev.name == seg.name and prev.hold_s == 0.0 and seg.open_to_m is None:
            t = np.concatenate([prev.t, prev.t[-1] + seg.t[1:] - seg.t[0]])
            grip = None if prev.grip_N is None or seg.grip_N is None else np.concatenate([prev.grip_N, seg.grip_N[1:]])
            out[-1] = Segment(prev.name, t, np.concatenate([prev.q, seg.q[1:]]), np.concatenate([prev.qd, seg.qd[1:]]),
                              grip_N=grip, open_to_m=prev.open_to_m, hold_s=seg.hold_s, notes=dict(prev.notes),
                              qdd=np.concatenate([prev.qdd, seg.qdd[1:]]))
        else:
            out.append(seg)
    return out


def trajectory_document(segments: Sequence[Segment], waypoints: Sequence[Waypoint], max_opening_m: float,
                        f_safe_N: float, target: dict[str, Any] | None, grasp_speed_m_s: float) -> dict[str, Any]:
    """The ``trajectory.json`` document of a pick (module docstring)."""
    segs = []
    for seg in merge_periods(segments):
        segs.append({"name": seg.name, "t_s": _rows(seg.t), "q_rad": _rows(seg.q), "qd_rad_s": _rows(seg.qd),
                     "qdd_rad_s2": _rows(seg.qdd),
                     "grip_N": None if seg.grip_N is None else _rows(seg.grip_N),
                     "open_to_m": seg.open_to_m, "hold_s": seg.hold_s,
                     "notes": {k: float(v) for k, v in seg.notes.items()}})
    t0 = waypoints[0].t if waypoints else 0.0
    return {"format": FORMAT, "joint_names": list(JOINT_NAMES), "sample_dt_s": SAMPLE_DT_S,
            "limits": {"position_lower_rad": LIMITS.lower.tolist(), "position_upper_rad": LIMITS.upper.tolist(),
                       "velocity_rad_s": LIMITS.velocity.tolist(), "acceleration_rad_s2": LIMITS.acceleration.tolist(),
                       "jerk_rad_s3": LIMITS.jerk.tolist()},
            "gripper": {"max_opening_m": max_opening_m, "f_safe_N": f_safe_N, "grasp_speed_m_s": grasp_speed_m_s},
            "segments": segs,
            "uproot_waypoints": [{"t_s": round(w.t - t0, 6), "position_m": _rows(w.position),
                                  "orientation_xyzw": _rows(w.orientation)} for w in waypoints],
            "target": target or {}}
