"""Run an exported pick (``pick_NN/trajectory.json``, format 1) on a lab's own Franka Panda.

An optional extra: the Panda library is not a dependency of the package. Loading, checking and
converting a file (``load_trajectory``, ``check_limits``, ``scale_speed``, ``controller_stream``) need
only this package (the file format and the finite differences are ``motion.export``'s and
``motion.trajectory``'s) and run without a robot; only ``run_on_panda(..., dry_run=False)`` imports the
library, inside the function, and says how to install it when it is missing (``pip install
panda-python``). Nothing here opens a connection other than to the robot's own address (libfranka's
arm and hand ports); the library's Desk client (its web interface) is not used.

**The library: panda-python (``panda_py``)**, not franky. The file is a 1 kHz sampled trajectory
whose timing is the planner's own (the uprooting segment runs at the plan's times). panda-python's
``controllers.JointPosition`` runs in libfranka's 1 kHz loop in C++ and tracks a position and
velocity target that Python sets (``set_control(q, dq)``), and ``Panda.create_context(frequency=1000)``
paces the Python loop at the same rate, so each sample becomes one tick, unchanged; a late Python
tick leaves the previous target a little longer (a torque controller has no motion-generator
discontinuity checks to trip) and delays the rest. ``Panda.move_to_joint_position`` is the slow
point-to-point move to the first sample and ``libfranka.Gripper`` drives the hand. franky's joint
motions (``JointMotion``, ``JointWaypointMotion``) re-time their waypoints with Ruckig inside the
library (its own time-optimal profile scaled by dynamics factors), which would replace the
planner's timing; franky 2.0's ``JointImpedanceTrackingMotion`` could track a streamed reference
too, but the pacing would be ours to write. ``JointPosition`` is a joint impedance (PD torque)
controller, not libfranka's internal joint position interface: it follows with finite stiffness
(its defaults), so the arm lags the samples slightly; the samples are jerk-limited within the
datasheet limits either way.

**Time scaling** (``speed_scale`` s in (0, 1]): the trajectory q(t) becomes q(s t), resampled every
``sample_dt_s`` by the quintic Hermite interpolant of each segment's q, qd and qdd (it reproduces
the cubic pieces of a jerk-limited profile exactly); velocity scales by s, acceleration by s^2,
jerk by s^3, so every limit the file met still holds. Where the file's jerk switches sign within a
sample interval the interpolant's jerk can exceed s^3 times the file's by a few per cent (2 % at
s = 0.5, measured on a bang-bang jerk profile), far below the limit itself; ``check_limits`` checks
the result again before anything is sent. Holds (``hold_s``) and the hand's commands are not
scaled: they are waits and events, not motion.

**The Franka Hand cannot squeeze 1-3 N.** Its grasp force is a motor current (Franka gives 70 N
continuous); a libfranka maintainer wrote that a grasp "will then still apply a force of at least 30
Newton" (github.com/frankarobotics/libfranka issue #111), users saw no difference between force
values, 1 N among them, on a sponge (frankarobotics/franka_ros issue #376) and measured a force other
than the one asked (libfranka issue #136). No documented minimum below that was found, so the
adapter refuses (``SqueezeRefusedError``) a squeeze below ``HAND_MIN_GRASP_FORCE_N`` = 30 N (or above
the continuous 70 N) instead of sending a grasp that would bruise the cap (the planner keeps the
squeeze under ``f_safe_N``, 3 N). ``squeeze="width"`` (an explicit option) maps every squeeze to a
width-controlled ``move`` to ``contact_width_m``, the width at which the pads just touch the cap
(measure it on the real cap): the hand then holds by position, the force is whatever the cap's
compression makes it, and **without fingertip force sensors the bruise limit is not enforced by the
hand**, nor sensed by anything. libfranka gives the grasp force in N without saying whether per
finger or in total (the file's ``grip_N`` is the total of both fingers); that is not verified here.

Not verified here: a run on a real Panda, the real-time behaviour of the 1 kHz loop, libfranka's
own reflexes and the hand's behaviour on a soft cap (``docs/franka.md``).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..motion.export import FORMAT, JOINT_NAMES
from ..motion.trajectory import finite_differences as divided_differences

LIMIT_KEYS = ("position_lower_rad", "position_upper_rad", "velocity_rad_s", "acceleration_rad_s2", "jerk_rad_s3")

SPACING_TOL_S = 1e-9        # sample spacing equal to sample_dt_s within this (the last may be shorter)
CONTINUITY_TOL_RAD = 1e-6   # segment k+1 starts where segment k ends within this
REST_TOL = 1e-6             # |qd| (rad/s) and |qdd| (rad/s^2) at a segment's ends
POSITION_TOL_RAD = 1e-6     # position limits are checked with this margin
#: The derivative checks' margins. The finite differences are divided differences, i.e. averages of the true
#: derivative over their stencil (positive kernels), so exact samples of a motion within its limits never read
#: above them; what the stored samples add is rounding. The exporter writes positions to 1e-10 rad
#: (motion/export.py), and a position error e reaches a velocity, acceleration and jerk at 1 ms by up to
#: 2e/dt, 4e/dt^2, 8e/dt^3 (2e-7 rad/s, 4e-4 rad/s^2, 0.8 rad/s^3): that bound, propagated through each
#: stencil's own spacing, is allowed on top of the limit, and a relative 1e-6 covers the rest (times to 1e-10 s).
POSITION_RESOLUTION_RAD = 1e-10
LIMIT_REL_TOL = 1e-6
#: The file's qd (sent to the controller as its velocity target) may differ from the positions' finite
#: differences (trapezoid rule) by this fraction of the velocity limit; a jerk-limited profile differs by
#: dt^2 j / 12, under 1e-3 rad/s at 1 ms.
QD_CONSISTENCY_FRACTION = 0.01

HAND_MIN_GRASP_FORCE_N = 30.0    # the least the Franka Hand's grasp applies (libfranka maintainers, module docstring)
HAND_CONTINUOUS_FORCE_N = 70.0   # the Franka Hand's continuous grasp force
DEFAULT_GRIPPER_SPEED_M_S = 0.02   # the hand's speed for a file that does not say (the default harvest.grasp_speed_m_s)
GRASP_EPSILON_M = 0.005          # libfranka's default grasp tolerance band
INSTALL_HINT = "pip install panda-python"


class SqueezeRefusedError(ValueError):
    """A squeeze the Franka Hand cannot command (below its minimum grasp force or above its continuous force)."""


class FrankaLibraryMissingError(ImportError):
    """panda-python (``panda_py``) is not installed."""


@dataclass(frozen=True)
class Limits:
    """The joint limits the file was planned within (its ``limits``), each (7,)."""

    position_lower_rad: np.ndarray
    position_upper_rad: np.ndarray
    velocity_rad_s: np.ndarray
    acceleration_rad_s2: np.ndarray
    jerk_rad_s3: np.ndarray


@dataclass(frozen=True)
class Segment:
    """One piece of the pick: samples every ``sample_dt_s`` from rest to rest and what the hand does."""

    name: str
    t_s: np.ndarray               # (n,) from 0
    q_rad: np.ndarray             # (n, 7)
    qd_rad_s: np.ndarray          # (n, 7)
    qdd_rad_s2: np.ndarray        # (n, 7)
    grip_N: np.ndarray | None     # (n,) total squeeze of both fingers; None: the hand stays as it is
    open_to_m: float | None       # open the hand to this width at the segment's start
    hold_s: float                 # wait this long at the end, holding position

    @property
    def motion_s(self) -> float:
        return float(self.t_s[-1])


@dataclass(frozen=True)
class UprootWaypoint:
    """A pose of the planned uprooting motion (the TCP in the world frame), kept for reference."""

    t_s: float
    position_m: np.ndarray         # (3,)
    orientation_xyzw: np.ndarray   # (4,)


@dataclass(frozen=True)
class Trajectory:
    """A loaded, validated ``trajectory.json`` (format 1)."""

    source: str
    sample_dt_s: float
    limits: Limits
    max_opening_m: float
    f_safe_N: float
    segments: tuple[Segment, ...]
    uproot_waypoints: tuple[UprootWaypoint, ...] = ()
    joint_names: tuple[str, ...] = JOINT_NAMES
    grasp_speed_m_s: float | None = None   # the fingers' closing speed the pick was planned for; None: not given

    @property
    def motion_s(self) -> float:
        """The moving time, holds excluded."""
        return sum(seg.motion_s for seg in self.segments)

    @property
    def hold_s(self) -> float:
        return sum(seg.hold_s for seg in self.segments)

    @property
    def duration_s(self) -> float:
        return self.motion_s + self.hold_s


# ---------------------------------------------------------------------------------------------------- loading


def load_trajectory(path: str | Path) -> Trajectory:
    """Read and validate ``path`` (format 1): one-line ``ValueError``s name the file, the segment and what is wrong."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
    return trajectory_from_dict(data, source=str(path))


def trajectory_from_dict(data: Any, source: str = "<trajectory>") -> Trajectory:
    """Validate a parsed format-1 document (``load_trajectory`` without the file)."""

    def fail(what: str) -> ValueError:
        return ValueError(f"{source}: {what}")

    if not isinstance(data, dict):
        raise fail("not a JSON object")
    if data.get("format") != FORMAT:
        raise fail(f"format {data.get('format')!r} is not {FORMAT} (this adapter reads trajectory format {FORMAT})")
    names = data.get("joint_names")
    if not isinstance(names, list):
        raise fail("joint_names is missing or not a list")
    if len(names) != len(JOINT_NAMES):
        raise fail(f"joint_names has {len(names)} joints, expected the Panda's 7 (panda_joint1..panda_joint7)")
    if tuple(names) != JOINT_NAMES:
        raise fail(f"joint_names {names} are not panda_joint1..panda_joint7 in order")
    dt = _number(data.get("sample_dt_s"), "sample_dt_s", fail)
    if dt <= 0.0:
        raise fail(f"sample_dt_s {dt} is not positive")
    limits = _limits(data.get("limits"), fail)
    gripper = data.get("gripper")
    if not isinstance(gripper, dict):
        raise fail("gripper is missing or not an object")
    max_opening_m = _number(gripper.get("max_opening_m"), "gripper.max_opening_m", fail)
    f_safe_N = _number(gripper.get("f_safe_N"), "gripper.f_safe_N", fail)
    if max_opening_m <= 0.0 or f_safe_N <= 0.0:
        raise fail("gripper.max_opening_m and gripper.f_safe_N must be positive")
    grasp_speed_m_s = None
    if gripper.get("grasp_speed_m_s") is not None:
        grasp_speed_m_s = _number(gripper["grasp_speed_m_s"], "gripper.grasp_speed_m_s", fail)
        if grasp_speed_m_s <= 0.0:
            raise fail(f"gripper.grasp_speed_m_s {grasp_speed_m_s} is not positive")
    raw_segments = data.get("segments")
    if not isinstance(raw_segments, list) or not raw_segments:
        raise fail("segments is missing or empty")
    segments: list[Segment] = []
    for k, raw in enumerate(raw_segments):
        seg = _segment(raw, k, dt, max_opening_m, fail)
        if segments:
            prev = segments[-1]
            gap = np.abs(seg.q_rad[0] - prev.q_rad[-1])
            if gap.max() > CONTINUITY_TOL_RAD:
                j = int(np.argmax(gap))
                raise fail(f"segment {k} '{seg.name}': starts {gap[j]:.3g} rad from where segment {k - 1} "
                           f"'{prev.name}' ends ({JOINT_NAMES[j]}); segments must join within "
                           f"{CONTINUITY_TOL_RAD:g} rad (a discontinuity)")
        segments.append(seg)
    waypoints = _waypoints(data.get("uproot_waypoints", []), fail)
    return Trajectory(source, dt, limits, max_opening_m, f_safe_N, tuple(segments), waypoints,
                      grasp_speed_m_s=grasp_speed_m_s)


def trajectory_to_dict(traj: Trajectory) -> dict[str, Any]:
    """The format-1 document of ``traj`` (``load_trajectory`` reads it back unchanged), e.g. to save a slowed copy."""
    lim = traj.limits
    return {
        "format": FORMAT,
        "joint_names": list(traj.joint_names),
        "sample_dt_s": traj.sample_dt_s,
        "limits": {key: getattr(lim, key).tolist() for key in LIMIT_KEYS},
        "gripper": {"max_opening_m": traj.max_opening_m, "f_safe_N": traj.f_safe_N,
                    **({} if traj.grasp_speed_m_s is None else {"grasp_speed_m_s": traj.grasp_speed_m_s})},
        "segments": [{"name": s.name, "t_s": s.t_s.tolist(), "q_rad": s.q_rad.tolist(), "qd_rad_s": s.qd_rad_s.tolist(),
                      "qdd_rad_s2": s.qdd_rad_s2.tolist(), "grip_N": None if s.grip_N is None else s.grip_N.tolist(),
                      "open_to_m": s.open_to_m, "hold_s": s.hold_s} for s in traj.segments],
        "uproot_waypoints": [{"t_s": w.t_s, "position_m": w.position_m.tolist(),
                              "orientation_xyzw": w.orientation_xyzw.tolist()} for w in traj.uproot_waypoints],
    }


def _number(value: Any, what: str, fail: Callable[[str], ValueError]) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise fail(f"{what} is {value!r}, not a finite number")
    return float(value)


def _array(value: Any, shape: tuple[int, ...], what: str, fail: Callable[[str], ValueError]) -> np.ndarray:
    """``value`` as a finite float array of ``shape`` (-1: any length)."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise fail(f"{what} is not a numeric array of shape {_shape_text(shape)}") from None
    if arr.ndim != len(shape) or any(want not in (-1, got) for want, got in zip(shape, arr.shape, strict=True)):
        raise fail(f"{what} has shape {_shape_text(arr.shape)}, expected {_shape_text(shape)}")
    if not np.all(np.isfinite(arr)):
        raise fail(f"{what} has a value that is not finite")
    return arr


def _shape_text(shape: Sequence[int]) -> str:
    return "(" + ", ".join("n" if s == -1 else str(s) for s in shape) + ")"


def _limits(raw: Any, fail: Callable[[str], ValueError]) -> Limits:
    if not isinstance(raw, dict):
        raise fail("limits is missing or not an object")
    arrays = {}
    for key in LIMIT_KEYS:
        if key not in raw:
            raise fail(f"limits.{key} is missing")
        arrays[key] = _array(raw[key], (7,), f"limits.{key}", fail)
    for key in LIMIT_KEYS[2:]:
        if np.any(arrays[key] <= 0.0):
            raise fail(f"limits.{key} has a value that is not positive")
    if np.any(arrays["position_lower_rad"] >= arrays["position_upper_rad"]):
        raise fail("limits.position_lower_rad is not below position_upper_rad for every joint")
    return Limits(**arrays)


def _segment(raw: Any, k: int, dt: float, max_opening_m: float, fail: Callable[[str], ValueError]) -> Segment:
    if not isinstance(raw, dict):
        raise fail(f"segment {k}: not an object")
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise fail(f"segment {k}: name is missing or not a string")
    where = f"segment {k} '{name}': "

    def seg_fail(what: str) -> ValueError:
        return fail(where + what)

    for key in ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2"):
        if key not in raw:
            raise seg_fail(f"{key} is missing")
    t = _array(raw["t_s"], (-1,), "t_s", seg_fail)
    n = len(t)
    if n == 0:
        raise seg_fail("t_s is empty")
    q = _array(raw["q_rad"], (n, 7), "q_rad", seg_fail)
    qd = _array(raw["qd_rad_s"], (n, 7), "qd_rad_s", seg_fail)
    qdd = _array(raw["qdd_rad_s2"], (n, 7), "qdd_rad_s2", seg_fail)
    if abs(t[0]) > SPACING_TOL_S:
        raise seg_fail(f"t_s starts at {t[0]:.9g} s, not 0")
    h = np.diff(t)
    if n > 1:
        off = np.abs(h[:-1] - dt)
        if off.size and off.max() > SPACING_TOL_S:
            i = int(np.argmax(off))
            raise seg_fail(f"bad sample spacing: t_s[{i + 1}] - t_s[{i}] = {h[i]:.9g} s is not sample_dt_s {dt:g} s "
                           f"(within {SPACING_TOL_S:g} s; only the last spacing may be shorter)")
        if not 0.0 < h[-1] <= dt + SPACING_TOL_S:
            raise seg_fail(f"bad sample spacing: the last spacing {h[-1]:.9g} s is not in (0, sample_dt_s {dt:g} s]")
    for end, i in (("start", 0), ("end", -1)):
        v, a = float(np.abs(qd[i]).max()), float(np.abs(qdd[i]).max())
        if v > REST_TOL or a > REST_TOL:
            raise seg_fail(f"does not {end} at rest: |qd| {v:.3g} rad/s, |qdd| {a:.3g} rad/s^2 at t = {t[i]:.4f} s "
                           f"(both must be 0 within {REST_TOL:g})")
    grip = raw.get("grip_N")
    if grip is not None:
        grip = _array(grip, (n,), "grip_N", seg_fail)
        if np.any(grip < 0.0):
            raise seg_fail("grip_N has a negative squeeze")
    open_to = raw.get("open_to_m")
    if open_to is not None:
        open_to = _number(open_to, "open_to_m", seg_fail)
        if not 0.0 <= open_to <= max_opening_m:
            raise seg_fail(f"open_to_m {open_to:g} m is outside [0, max_opening_m {max_opening_m:g} m]")
    hold = _number(raw.get("hold_s", 0.0), "hold_s", seg_fail)
    if hold < 0.0:
        raise seg_fail(f"hold_s {hold:g} s is negative")
    return Segment(name, t, q, qd, qdd, grip, open_to, hold)


def _waypoints(raw: Any, fail: Callable[[str], ValueError]) -> tuple[UprootWaypoint, ...]:
    if not isinstance(raw, list):
        raise fail("uproot_waypoints is not a list")
    out = []
    for i, w in enumerate(raw):
        if not isinstance(w, dict):
            raise fail(f"uproot_waypoints[{i}] is not an object")
        out.append(UprootWaypoint(_number(w.get("t_s"), f"uproot_waypoints[{i}].t_s", fail),
                                  _array(w.get("position_m"), (3,), f"uproot_waypoints[{i}].position_m", fail),
                                  _array(w.get("orientation_xyzw"), (4,), f"uproot_waypoints[{i}].orientation_xyzw",
                                         fail)))
    return tuple(out)


# ----------------------------------------------------------------------------------------------- limit check


def rounding_bounds(t_s: np.ndarray, error_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The most a position error of ``error_rad`` per sample changes each of ``divided_differences`` (same shapes
    along time): the divided differences applied to the worst-case error, by the triangle inequality."""
    t = np.asarray(t_s, dtype=float)
    b1 = 2.0 * error_rad / np.diff(t)
    b2 = (b1[1:] + b1[:-1]) / (t[2:] - t[:-2])
    b3 = (b2[1:] + b2[:-1]) / (t[3:] - t[:-3])
    return b1, 2.0 * b2, 6.0 * b3


def _fractions(fractions: float | Mapping[str, float] | Any) -> tuple[float, float, float]:
    """(velocity, acceleration, jerk) fractions from a number, a mapping or an object with those attributes."""
    if isinstance(fractions, int | float) and not isinstance(fractions, bool):
        out = (float(fractions),) * 3
    elif isinstance(fractions, Mapping):
        out = tuple(float(fractions.get(k, 1.0)) for k in ("velocity", "acceleration", "jerk"))
    else:
        out = tuple(float(getattr(fractions, k)) for k in ("velocity", "acceleration", "jerk"))
    if not all(f > 0.0 for f in out):
        raise ValueError(f"limit fractions must be positive, got {out}")
    return out  # type: ignore[return-value]


def check_limits(traj: Trajectory, fractions: float | Mapping[str, float] | Any = 1.0, *,
                 rel_tol: float = LIMIT_REL_TOL, position_resolution_rad: float = POSITION_RESOLUTION_RAD) -> list[str]:
    """What in ``traj`` breaks the file's own ``limits``, in words (an empty list: nothing), the check a lab runs
    before sending a file to its robot.

    Per segment and joint: positions against the position limits (within ``POSITION_TOL_RAD``); the velocity,
    acceleration and jerk of the q samples by divided differences (``divided_differences``) and the file's qd
    (the controller's velocity target) against ``fractions`` (one number, or velocity/acceleration/jerk by name
    or attribute) times the limits, with margins for rounding only: what a position error of
    ``position_resolution_rad`` can make of each difference (``rounding_bounds``) and a relative ``rel_tol``
    (``LIMIT_REL_TOL``); and the file's qd against the positions' differences (``QD_CONSISTENCY_FRACTION`` of the
    velocity limit). The worst sample of each (segment, joint, quantity) is reported, with its time from the
    segment's start."""
    fv, fa, fj = _fractions(fractions)
    lim = traj.limits
    bad: list[str] = []
    for k, seg in enumerate(traj.segments):
        t, q = seg.t_s, seg.q_rad
        where = f"segment {k} '{seg.name}'"
        for j, joint in enumerate(JOINT_NAMES):
            i = int(np.argmin(q[:, j]))
            if q[i, j] < lim.position_lower_rad[j] - POSITION_TOL_RAD:
                bad.append(f"{where}, {joint}: position {q[i, j]:.4f} rad at t = {t[i]:.3f} s is below the lower "
                           f"limit {lim.position_lower_rad[j]:.4f} rad")
            i = int(np.argmax(q[:, j]))
            if q[i, j] > lim.position_upper_rad[j] + POSITION_TOL_RAD:
                bad.append(f"{where}, {joint}: position {q[i, j]:.4f} rad at t = {t[i]:.3f} s is above the upper "
                           f"limit {lim.position_upper_rad[j]:.4f} rad")
        if len(t) >= 2:
            v, a, jerk = divided_differences(t, q)
            bv, ba, bj = rounding_bounds(t, position_resolution_rad)
        else:
            v = a = jerk = np.zeros((0, 7))
            bv = ba = bj = np.zeros(0)
        centres = [0.5 * (t[1:] + t[:-1]), t[1:-1], 0.5 * (t[1:-2] + t[2:-1])]
        checks = [("velocity", v, bv, centres[0], fv, lim.velocity_rad_s, "rad/s"),
                  ("commanded velocity qd_rad_s", seg.qd_rad_s, np.zeros(len(t)), t, fv, lim.velocity_rad_s, "rad/s"),
                  ("acceleration", a, ba, centres[1], fa, lim.acceleration_rad_s2, "rad/s^2"),
                  ("jerk", jerk, bj, centres[2], fj, lim.jerk_rad_s3, "rad/s^3")]
        for what, values, bound, times, frac, limit, unit in checks:
            if not len(values):
                continue
            over = np.abs(values) - (frac * limit * (1.0 + rel_tol) + bound[:, None])
            ratio = np.abs(values) / (frac * limit)
            for j in np.flatnonzero(over.max(axis=0) > 0.0):
                i = int(np.argmax(np.where(over[:, j] > 0.0, ratio[:, j], -np.inf)))
                bad.append(f"{where}, {JOINT_NAMES[j]}: {what} {values[i, j]:.4g} {unit} at t = {times[i]:.3f} s "
                           f"exceeds {frac:g} x the limit {limit[j]:.4g} {unit}")
        if len(t) >= 2:
            err = np.abs(v - 0.5 * (seg.qd_rad_s[1:] + seg.qd_rad_s[:-1]))
            ratio = (err - bv[:, None]) / (QD_CONSISTENCY_FRACTION * lim.velocity_rad_s)
            if ratio.max() > 1.0:
                i, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
                bad.append(f"{where}, {JOINT_NAMES[j]}: qd_rad_s differs from the positions' finite differences by "
                           f"{err[i, j]:.3g} rad/s at t = {centres[0][i]:.3f} s (more than "
                           f"{QD_CONSISTENCY_FRACTION:.0%} of the velocity limit)")
    return bad


# ------------------------------------------------------------------------------------------ time scaling


def scale_speed(traj: Trajectory, speed_scale: float) -> Trajectory:
    """``traj`` run ``speed_scale`` times as fast (s in (0, 1]: slower), resampled every ``sample_dt_s``: q(s t),
    so velocity scales by s, acceleration by s^2, jerk by s^3 and every limit still holds (module docstring).
    Holds, hand widths and the squeeze values are kept; the squeeze is resampled along the new times."""
    s = float(speed_scale)
    if not 0.0 < s <= 1.0:
        raise ValueError(f"speed_scale must be in (0, 1], got {speed_scale}: above 1 the file's limits no longer hold")
    if s == 1.0:
        return traj
    segments = tuple(_resample(seg, traj.sample_dt_s, s) for seg in traj.segments)
    waypoints = tuple(replace(w, t_s=w.t_s / s) for w in traj.uproot_waypoints)
    return replace(traj, segments=segments, uproot_waypoints=waypoints)


def _resample(seg: Segment, dt_s: float, speed_scale: float) -> Segment:
    """``seg`` at s = ``speed_scale`` sampled every ``dt_s`` by the quintic Hermite interpolant of (q, qd, qdd)."""
    from scipy.interpolate import BPoly

    s = speed_scale
    if len(seg.t_s) < 2:
        return seg
    T = seg.motion_s / s
    m = math.floor(T / dt_s + 1e-9)
    t_new = np.arange(m + 1) * dt_s
    if T - t_new[-1] > SPACING_TOL_S:        # the last, shorter sample
        t_new = np.append(t_new, T)
    else:                                    # on the grid
        t_new[-1] = T
    if len(t_new) < 2:
        t_new = np.array([0.0, T])
    tau = np.clip(t_new * s, 0.0, seg.motion_s)
    poly = BPoly.from_derivatives(seg.t_s, np.stack([seg.q_rad, seg.qd_rad_s, seg.qdd_rad_s2], axis=1))
    q = poly(tau)
    qd = poly.derivative(1)(tau) * s
    qdd = poly.derivative(2)(tau) * s * s
    for i in (0, -1):                        # the ends exactly as the file had them (at rest, joined)
        q[i], qd[i], qdd[i] = seg.q_rad[i], seg.qd_rad_s[i] * s, seg.qdd_rad_s2[i] * s * s
    grip = None if seg.grip_N is None else np.interp(tau, seg.t_s, seg.grip_N)
    return replace(seg, t_s=t_new, q_rad=q, qd_rad_s=qd, qdd_rad_s2=qdd, grip_N=grip)


# -------------------------------------------------------------------------------------- the controller stream


@dataclass(frozen=True)
class GripperCommand:
    """One command to the Franka Hand, issued after the tick ``tick`` has been commanded (the arm at rest)."""

    tick: int
    t_s: float
    segment: str
    action: Literal["move", "grasp"]
    width_m: float
    speed_m_s: float
    force_N: float | None = None          # grasp only
    epsilon_inner_m: float = GRASP_EPSILON_M
    epsilon_outer_m: float = GRASP_EPSILON_M
    squeeze_N: float | None = None        # the squeeze the file asked for (a "move" mapped from it: not applied)

    def describe(self) -> str:
        if self.action == "grasp":
            return (f"tick {self.tick} ({self.t_s:.3f} s) '{self.segment}': grasp with {self.force_N:g} N "
                    f"towards {self.width_m:.4f} m at {self.speed_m_s:g} m/s")
        mapped = ""
        if self.squeeze_N is not None:
            mapped = f" (squeeze {self.squeeze_N:.3g} N mapped to a width: not force-controlled)"
        return (f"tick {self.tick} ({self.t_s:.3f} s) '{self.segment}': move to {self.width_m:.4f} m "
                f"at {self.speed_m_s:g} m/s{mapped}")


@dataclass(frozen=True)
class ControllerStream:
    """The per-tick commands of a 1 kHz joint position controller: the samples of every segment one after another
    (a segment's first sample, equal to the previous segment's last, is not repeated), each hold as repeated last
    samples with zero velocity, and the hand's commands at segment starts. Iterating gives
    ``(t_s, q_rad, qd_rad_s, commands)`` per tick, ``commands`` a tuple of ``GripperCommand`` or None."""

    rate_hz: float
    t_s: np.ndarray                 # (N,) tick / rate_hz
    q_rad: np.ndarray               # (N, 7)
    qd_rad_s: np.ndarray            # (N, 7)
    segment_index: np.ndarray       # (N,) the segment (or its hold) each tick belongs to
    segment_names: tuple[str, ...]
    segment_start_tick: tuple[int, ...]   # the tick holding each segment's first sample
    gripper_commands: tuple[GripperCommand, ...]
    notes: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        return (len(self.t_s) - 1) / self.rate_hz

    def commands_at(self) -> dict[int, tuple[GripperCommand, ...]]:
        out: dict[int, list[GripperCommand]] = {}
        for cmd in self.gripper_commands:
            out.setdefault(cmd.tick, []).append(cmd)
        return {tick: tuple(cmds) for tick, cmds in out.items()}

    def __iter__(self) -> Iterator[tuple[float, np.ndarray, np.ndarray, tuple[GripperCommand, ...] | None]]:
        at = self.commands_at()
        for i in range(len(self.t_s)):
            yield float(self.t_s[i]), self.q_rad[i], self.qd_rad_s[i], at.get(i)


def controller_stream(traj: Trajectory, rate_hz: float = 1000.0, *, squeeze: Literal["force", "width"] = "force",
                      contact_width_m: float | None = None, gripper_speed_m_s: float | None = None,
                      hand_min_force_N: float = HAND_MIN_GRASP_FORCE_N,
                      hand_max_force_N: float = HAND_CONTINUOUS_FORCE_N) -> ControllerStream:
    """Expand ``traj`` into the ticks a joint position controller at ``rate_hz`` receives (``ControllerStream``).

    Each sample is one tick (at another rate than the file's the segments are resampled first); a segment's
    last, shorter sample interval takes a full tick, so the stream has ``1 + sum(ceil(t_end rate) + round(hold
    rate))`` ticks. Hand commands, at the tick of each segment's first sample: ``open_to_m`` opens (a width
    ``move``); a segment with ``grip_N`` closes once, with the segment's largest squeeze, unless the hand already
    holds (a force the hand cannot change mid-grasp: later, different values are only noted). ``squeeze="force"``
    sends a force ``grasp`` and raises ``SqueezeRefusedError`` for a squeeze outside [``hand_min_force_N``,
    ``hand_max_force_N``]; ``squeeze="width"`` sends a ``move`` to ``contact_width_m`` instead, for every squeeze
    (the squeeze is then not force-controlled: the bruise limit is not enforced by the hand). The hand moves at
    ``gripper_speed_m_s``; None: the file's ``gripper.grasp_speed_m_s`` (the speed its close was timed for), else
    ``DEFAULT_GRIPPER_SPEED_M_S``."""
    if rate_hz <= 0.0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    if squeeze not in ("force", "width"):
        raise ValueError(f"squeeze must be 'force' or 'width', got {squeeze!r}")
    if gripper_speed_m_s is None:
        gripper_speed_m_s = traj.grasp_speed_m_s if traj.grasp_speed_m_s is not None else DEFAULT_GRIPPER_SPEED_M_S
    if gripper_speed_m_s <= 0.0:
        raise ValueError(f"gripper_speed_m_s must be positive, got {gripper_speed_m_s}")
    if contact_width_m is not None and not 0.0 < contact_width_m <= traj.max_opening_m:
        raise ValueError(f"contact_width_m {contact_width_m} m is outside (0, max_opening_m {traj.max_opening_m} m]")
    dt = 1.0 / rate_hz
    segments = traj.segments
    if abs(dt - traj.sample_dt_s) > 1e-12:
        segments = tuple(_resample(seg, dt, 1.0) for seg in segments)
    qs: list[np.ndarray] = []
    qds: list[np.ndarray] = []
    index: list[np.ndarray] = []
    starts: list[int] = []
    commands: list[GripperCommand] = []
    notes: list[str] = []
    n_ticks = 0
    hand = "as it is"              # or "open", "closed"
    opened_to: float | None = None
    held_N: float | None = None    # the force of the grasp the hand holds (force mode)
    for k, seg in enumerate(segments):
        first = 0 if k == 0 else 1
        start = 0 if k == 0 else n_ticks - 1
        starts.append(start)
        qs.append(seg.q_rad[first:])
        qds.append(seg.qd_rad_s[first:])
        index.append(np.full(len(seg.t_s) - first, k))
        n_ticks += len(seg.t_s) - first
        n_hold = round(seg.hold_s * rate_hz)
        if n_hold:
            qs.append(np.repeat(seg.q_rad[-1:], n_hold, axis=0))
            qds.append(np.zeros((n_hold, 7)))
            index.append(np.full(n_hold, k))
            n_ticks += n_hold
        t_start = start * dt
        if seg.open_to_m is not None:
            commands.append(GripperCommand(start, t_start, seg.name, "move", seg.open_to_m, gripper_speed_m_s))
            hand, opened_to, held_N = "open", seg.open_to_m, None
        if seg.grip_N is None:
            continue
        force = float(seg.grip_N.max())
        if force <= 0.0:
            notes.append(f"segment {k} '{seg.name}': grip_N is zero throughout; no hand command")
            continue
        if hand == "closed":
            if held_N is not None and abs(force - held_N) > 1e-6:
                notes.append(f"segment {k} '{seg.name}': squeeze {force:.3g} N not applied, the hand keeps its grasp "
                             "(the Franka Hand takes one force per grasp)")
            continue
        where = f"{traj.source}: segment {k} '{seg.name}'"
        if squeeze == "width":
            if contact_width_m is None:
                raise ValueError(f"{where}: squeeze='width' needs contact_width_m, the finger width (m) at which the "
                                 "pads just touch the cap")
            if opened_to is not None and contact_width_m > opened_to + 1e-9:
                raise ValueError(f"{where}: contact_width_m {contact_width_m:g} m is wider than the {opened_to:g} m "
                                 "the hand was opened to: the fingers would open, not close, onto the cap")
            commands.append(GripperCommand(start, t_start, seg.name, "move", contact_width_m, gripper_speed_m_s,
                                           squeeze_N=force))
            notes.append(f"segment {k} '{seg.name}': squeeze {force:.3g} N mapped to a width move to "
                         f"{contact_width_m:.4f} m; the force is not controlled and the bruise limit "
                         f"({traj.f_safe_N:g} N) is not enforced by the hand")
        else:
            if force < hand_min_force_N:
                raise SqueezeRefusedError(
                    f"{where}: a squeeze of {force:.3g} N is below the {hand_min_force_N:g} N the Franka Hand's grasp "
                    f"applies at least (a cap bruises above {traj.f_safe_N:g} N); not sent. squeeze='width' with "
                    "contact_width_m closes to a width instead (not force-controlled: the bruise limit is then not "
                    "enforced by the hand)")
            if force > hand_max_force_N:
                raise SqueezeRefusedError(f"{where}: a squeeze of {force:.3g} N is above the Franka Hand's continuous "
                                     f"{hand_max_force_N:g} N; not sent")
            width = 0.0 if contact_width_m is None else contact_width_m
            outer = (opened_to or traj.max_opening_m) if contact_width_m is None else GRASP_EPSILON_M
            commands.append(GripperCommand(start, t_start, seg.name, "grasp", width, gripper_speed_m_s, force_N=force,
                                           epsilon_outer_m=outer, squeeze_N=force))
            held_N = force
        hand = "closed"
    q = np.concatenate(qs)
    return ControllerStream(rate_hz, np.arange(len(q)) * dt, q, np.concatenate(qds), np.concatenate(index),
                            tuple(seg.name for seg in segments), tuple(starts), tuple(commands), tuple(notes))


# ------------------------------------------------------------------------------------------------ the robot


@dataclass
class RunPlan:
    """What ``run_on_panda`` does (or did): the checks passed, the move to the start, the stream and the hand."""

    source: str
    robot_ip: str
    speed_scale: float
    stream: ControllerStream
    motion_s: float                   # the file's moving time, holds excluded
    scaled_motion_s: float            # after speed_scale
    hold_s: float
    start_q_rad: np.ndarray
    start_speed_factor: float
    dry_run: bool
    executed: bool = False
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        s = self.stream
        out = [f"{self.source} -> {self.robot_ip}" + (" (dry run: nothing is sent)" if self.dry_run else ""),
               f"speed_scale {self.speed_scale:g}: motion {self.motion_s:.3f} s -> {self.scaled_motion_s:.3f} s, holds "
               f"{self.hold_s:.3f} s; {len(s)} ticks at {s.rate_hz:g} Hz ({s.duration_s:.3f} s); limits OK",
               f"1. point-to-point move to the first sample (panda_py move_to_joint_position, speed_factor "
               f"{self.start_speed_factor:g}): q = [{', '.join(f'{v:.4f}' for v in self.start_q_rad)}] rad",
               "2. stream (controllers.JointPosition, create_context at the rate):"]
        ends = [*s.segment_start_tick[1:], len(s) - 1]
        for k, name in enumerate(s.segment_names):
            out.append(f"   segment {k} '{name}': ticks {s.segment_start_tick[k]}-{ends[k]}")
        out += [f"   hand: {cmd.describe()}" for cmd in s.gripper_commands]
        out += [f"   note: {note}" for note in (*s.notes, *self.notes)]
        return out


def run_on_panda(path: str | Path, robot_ip: str, *, speed_scale: float = 1.0, dry_run: bool = False,
                 squeeze: Literal["force", "width"] = "force", contact_width_m: float | None = None,
                 fractions: float | Mapping[str, float] | Any = 1.0, rate_hz: float = 1000.0,
                 start_speed_factor: float = 0.1, gripper_speed_m_s: float | None = None,
                 hand_min_force_N: float = HAND_MIN_GRASP_FORCE_N,
                 echo: Callable[[str], None] | None = print) -> RunPlan:
    """Run the pick in ``path`` on the Panda at ``robot_ip`` (panda-python), or with ``dry_run`` only plan it.

    Loads and validates the file, refuses it if ``check_limits`` (with ``fractions``) finds anything, slows it by
    ``speed_scale`` (``scale_speed``; checked again), converts it (``controller_stream``: the squeeze options are
    there) and prints the plan through ``echo``. Then, unless ``dry_run``: connects to the arm and the hand, moves
    the arm to the first sample slowly with the library's own point-to-point move (the arm may be anywhere),
    starts a ``JointPosition`` controller and streams the ticks at ``rate_hz``, issuing each hand command after its
    tick (the arm at rest; the controller holds it while the hand moves), and stops the controller at the end or on
    any error. A failed hand command stops the run. Returns the plan."""
    traj = load_trajectory(path)
    scaled = scale_speed(traj, speed_scale)
    for which, checked in (("", traj), (f" at speed_scale {speed_scale:g}", scaled)):
        problems = check_limits(checked, fractions)
        if problems:
            more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
            raise ValueError(f"{traj.source}: breaks its limits{which}, not sent: {problems[0]}{more}")
    stream = controller_stream(scaled, rate_hz, squeeze=squeeze, contact_width_m=contact_width_m,
                               gripper_speed_m_s=gripper_speed_m_s, hand_min_force_N=hand_min_force_N)
    plan = RunPlan(traj.source, robot_ip, float(speed_scale), stream, traj.motion_s, scaled.motion_s, scaled.hold_s,
                   stream.q_rad[0].copy(), start_speed_factor, dry_run)
    if echo is not None:
        for line in plan.lines():
            echo(line)
    if dry_run:
        return plan
    _execute(plan, _import_panda_py(), echo)
    plan.executed = True
    return plan


def _import_panda_py() -> Any:
    """panda_py with its ``controllers`` and ``libfranka`` modules, or a one-line ``FrankaLibraryMissingError``."""
    try:
        module = importlib.import_module("panda_py")
        importlib.import_module("panda_py.controllers")
        importlib.import_module("panda_py.libfranka")
    except ImportError:
        raise FrankaLibraryMissingError(f"run_on_panda needs panda-python, which is not installed: {INSTALL_HINT} "
                                   "(the build whose libfranka matches the robot's system version: docs/franka.md)"
                                   ) from None
    return module


def _execute(plan: RunPlan, panda_py: Any, echo: Callable[[str], None] | None) -> None:
    """Send ``plan`` to the robot (``run_on_panda``)."""
    stream = plan.stream
    controllers = sys.modules["panda_py.controllers"]
    libfranka = sys.modules["panda_py.libfranka"]
    panda = panda_py.Panda(plan.robot_ip)
    gripper = libfranka.Gripper(plan.robot_ip) if stream.gripper_commands else None
    if gripper is not None:
        max_width_m = float(gripper.read_once().max_width)
        widest = max(cmd.width_m for cmd in stream.gripper_commands)
        if widest > max_width_m + 1e-4:
            raise RuntimeError(f"{plan.source}: the hand reports a max width of {max_width_m:.4f} m, the plan opens "
                               f"it to {widest:.4f} m (home the hand: gripper.homing())")
    q0 = stream.q_rad[0]
    if not panda.move_to_joint_position(q0, speed_factor=plan.start_speed_factor):
        raise RuntimeError(f"{plan.source}: the move to the first sample did not reach it")
    off = float(np.abs(np.asarray(panda.q, dtype=float) - q0).max())
    if off > 0.01:
        raise RuntimeError(f"{plan.source}: the arm is {off:.4f} rad from the first sample after the move; "
                           "not streaming")
    ctrl = controllers.JointPosition()
    panda.start_controller(ctrl)
    at = stream.commands_at()
    ends = sorted({*at, len(stream) - 1})
    i = 0
    try:
        for end in ends:            # stream up to the next hand command (or the end), then issue it
            with panda.create_context(frequency=stream.rate_hz, max_iter=end - i + 1) as ctx:
                while ctx.ok() and i <= end:
                    ctrl.set_control(stream.q_rad[i], stream.qd_rad_s[i])
                    i += 1
            if i != end + 1:
                raise RuntimeError(f"{plan.source}: the control loop stopped at tick {i} of {len(stream)}")
            for cmd in at.get(end, ()):
                if echo is not None:
                    echo(f"hand: {cmd.describe()}")
                if cmd.action == "grasp":
                    done = gripper.grasp(cmd.width_m, cmd.speed_m_s, cmd.force_N, cmd.epsilon_inner_m,
                                         cmd.epsilon_outer_m)
                else:
                    done = gripper.move(cmd.width_m, cmd.speed_m_s)
                if not done:
                    raise RuntimeError(f"{plan.source}: the hand's {cmd.action} failed at {cmd.describe()}")
    finally:
        panda.stop_controller()


# ---------------------------------------------------------------------------------------------- command line


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mushroom_harvest.robot.franka check FILE...`` / ``run FILE --robot-ip IP [--dry-run] ...``."""
    parser = argparse.ArgumentParser(prog="python -m mushroom_harvest.robot.franka", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    check = sub.add_parser("check", help="validate files and check them against their limits")
    check.add_argument("files", nargs="+", type=Path)
    check.add_argument("--fraction", type=float, default=1.0, help="fraction of the limits to check against")
    run = sub.add_parser("run", help="run one file on a Panda (panda-python)")
    run.add_argument("file", type=Path)
    run.add_argument("--robot-ip", required=True)
    run.add_argument("--speed-scale", type=float, default=1.0)
    run.add_argument("--dry-run", action="store_true")
    run.add_argument("--squeeze", choices=("force", "width"), default="force")
    run.add_argument("--contact-width-m", type=float, default=None)
    run.add_argument("--gripper-speed-m-s", type=float, default=None,
                     help="the hand's speed (default: the file's gripper.grasp_speed_m_s, else 0.02)")
    args = parser.parse_args(argv)
    if args.command == "check":
        failed = 0
        for file in args.files:
            try:
                problems = check_limits(load_trajectory(file), args.fraction)
            except (ValueError, OSError) as exc:
                problems = [str(exc)]
            failed += bool(problems)
            print(f"{file}: " + ("OK" if not problems else f"{len(problems)} problem(s)"))
            for problem in problems:
                print(f"  {problem}")
        return 1 if failed else 0
    try:
        run_on_panda(args.file, args.robot_ip, speed_scale=args.speed_scale, dry_run=args.dry_run,
                     squeeze=args.squeeze, contact_width_m=args.contact_width_m,
                     gripper_speed_m_s=args.gripper_speed_m_s)
    except (ValueError, ImportError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
