"""Time-optimal, jerk-limited timing of arm motions within the Panda's limits, sampled at 1 kHz.

A real Panda takes joint commands every millisecond and stops with a "discontinuity" reflex when
they jump in velocity, acceleration or jerk (libfranka), so every segment of a pick is sampled
every ``SAMPLE_DT_S`` = 1 ms with positions, velocities and accelerations, starts and ends at rest
(velocity and acceleration zero: segments join smoothly) and stays within the datasheet's position,
velocity, acceleration and jerk limits (``panda.LIMITS``) times the configured fractions. The same
samples are what the simulated real world runs and what ``trajectory.json`` exports.

Three kinds of segment make a pick:

- free-space paths (RRT-Connect's joint waypoints): each straight joint-space piece ``q(s) = q_a +
  s (q_b - q_a)`` is timed by Ruckig (the community library: offline, no cloud) as a 1-D,
  rest-to-rest, time-optimal profile of the path parameter ``s`` whose velocity, acceleration and jerk
  bounds are the tightest any joint allows (``v_j / |dq_j|`` and likewise): the path stays a
  straight line in joint space (collision-checked as planned) and every joint is within its limits
  exactly; the arm stops at each waypoint (the simplified paths have few);
- straight Cartesian moves (descent onto the cap, lift): the dense IK samples of the line as a C2
  spline ``q(s)``, ``s`` timed by Ruckig within the TCP's speed and acceleration and the joints'
  first-order bounds, then checked by finite differences and slowed until every limit holds
  (``q' s'`` for velocity; ``q' s'' + q'' s'^2`` and the jerk's extra terms are the reason for the check);
- the uprooting segment: the IK of the plan's poses at the plan's own times, as a quintic spline at
  rest (velocity and acceleration zero) at both ends, stretched uniformly in time only if it
  breaks a limit (a stretch by k divides velocity by k, acceleration by k^2, jerk by k^3).

``check_limits`` is the finite-difference check of all four limits a lab would run on an exported file.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from ruckig import DurationDiscretization, InputParameter, Result, Ruckig, Trajectory
from scipy.interpolate import CubicSpline, make_interp_spline

from ..panda import LIMITS

SAMPLE_DT_S = 0.001     # libfranka's control rate: the exported and the executed samples
#: Finite differences of samples of a profile within its limits are averages of the profile's own
#: derivatives (never above the limit); the tolerance covers rounding only.
LIMIT_TOL = 1e-6


@dataclass
class Segment:
    """A timed piece of a pick: joint positions, velocities and accelerations at ``t`` (s from the
    segment's start) and what the hand does during it."""

    name: str
    t: np.ndarray                     # (n,)
    q: np.ndarray                     # (n, 7)
    qd: np.ndarray                    # (n, 7)
    grip_N: np.ndarray | None = None  # (n,) total squeeze commanded along the segment, None: unchanged
    open_to_m: float | None = None    # open the hand to this width at the segment's start
    hold_s: float = 0.0               # wait at the end (hand settling, a drop)
    notes: dict[str, float] = field(default_factory=dict)
    qdd: np.ndarray | None = None     # (n, 7); None: from finite differences of qd
    centre: bool = False              # a close the robot may run compliant (robot.world.RealWorld.close_centred)

    def __post_init__(self) -> None:
        if self.qdd is None:
            self.qdd = np.gradient(self.qd, self.t, axis=0) if len(self.t) > 2 else np.zeros_like(self.qd)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1]) + self.hold_s


@dataclass(frozen=True)
class Fractions:
    """The fractions of the Panda's datasheet limits a motion may use (``harvest.*_fraction``)."""

    velocity: float = 1.0
    acceleration: float = 1.0
    jerk: float = 1.0

    @property
    def v(self) -> np.ndarray:
        return LIMITS.velocity * self.velocity

    @property
    def a(self) -> np.ndarray:
        return LIMITS.acceleration * self.acceleration

    @property
    def j(self) -> np.ndarray:
        return LIMITS.jerk * self.jerk


def unit_profile(v_s: float, a_s: float, j_s: float, dt: float = SAMPLE_DT_S) -> np.ndarray:
    """Ruckig's time-optimal rest-to-rest profile of a path parameter ``s`` from 0 to 1 under
    ``|s'| <= v_s``, ``|s''| <= a_s``, ``|s'''| <= j_s``, its duration a whole number of ``dt``,
    sampled every ``dt``: rows ``(s, s', s'')``, shape (n, 3)."""
    otg = Ruckig(1, dt)
    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [1.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v_s], [a_s], [j_s]
    inp.duration_discretization = DurationDiscretization.Discrete
    traj = Trajectory(1)
    result = otg.calculate(inp, traj)
    if result not in (Result.Working, Result.Finished):
        raise ValueError(f"Ruckig could not time the profile ({result}; limits {v_s}, {a_s}, {j_s})")
    n = round(traj.duration / dt)
    out = np.empty((n + 1, 3))
    for k in range(n + 1):
        p, v, a = traj.at_time(k * dt)
        out[k] = (p[0], v[0], a[0])
    out[-1] = (1.0, 0.0, 0.0)
    return out


def time_joint_path(path: np.ndarray, fractions: Fractions, dt: float = SAMPLE_DT_S) -> tuple[
        np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Times, positions, velocities and accelerations every ``dt`` along a piecewise-linear joint
    path, each piece a jerk-limited rest-to-rest profile (module docstring)."""
    qs, qds, qdds = [path[:1]], [np.zeros((1, 7))], [np.zeros((1, 7))]
    for qa, qb in itertools.pairwise(path):
        dq = qb - qa
        d = np.abs(dq)
        if d.max() < 1e-9:
            continue
        moving = d > 1e-9
        bound = [float(np.min(lim[moving] / d[moving])) for lim in (fractions.v, fractions.a, fractions.j)]
        prof = unit_profile(*bound, dt=dt)[1:]
        qs.append(qa + prof[:, :1] * dq)
        qds.append(prof[:, 1:2] * dq)
        qdds.append(prof[:, 2:3] * dq)
    q = np.concatenate(qs)
    return np.arange(len(q)) * dt, q, np.concatenate(qds), np.concatenate(qdds)


def time_dense_path(qs: np.ndarray, length_m: float, speed_m_s: float, accel_m_s2: float, fractions: Fractions,
                    dt: float = SAMPLE_DT_S) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Time a dense joint path ``qs`` (IK samples of a straight TCP line of ``length_m``, evenly
    spaced) rest to rest at the TCP speed and acceleration and within the joint limits."""
    n = len(qs)
    still = (np.array([0.0, dt]), np.stack([qs[0], qs[-1]]), np.zeros((2, 7)), np.zeros((2, 7)))
    if n < 2 or float(np.abs(qs[-1] - qs[0]).max()) < 1e-9:
        return still                   # nothing to move (a lift that starts at its height)
    s_grid = np.linspace(0.0, 1.0, n)
    spline = CubicSpline(s_grid, qs, axis=0) if n > 2 else make_interp_spline(s_grid, qs, k=1, axis=0)
    dq_ds = np.abs(spline(s_grid, 1)).max(axis=0)
    moving = dq_ds > 1e-9
    if not moving.any():
        return still
    scale = max(length_m, 1e-9)
    # the TCP's own jerk is left to the joints' bound: a straight line's TCP jerk is s''' L
    bound = np.array([speed_m_s / scale, accel_m_s2 / scale, np.inf])
    for k, lim in enumerate((fractions.v, fractions.a, fractions.j)):
        bound[k] = min(bound[k], float(np.min(lim[moving] / dq_ds[moving])))
    for _ in range(20):
        prof = unit_profile(*bound, dt=dt)
        s, sd, sdd = prof[:, 0], prof[:, 1:2], prof[:, 2:3]
        d1, d2 = spline(s, 1), spline(s, 2)
        t, q = np.arange(len(s)) * dt, spline(s)
        q[0], q[-1] = qs[0], qs[-1]
        qd, qdd = d1 * sd, d1 * sdd + d2 * sd**2
        if not check_limits(t, q, fractions):
            return t, q, qd, qdd
        bound *= np.array([0.9, 0.81, 0.729])   # as if the profile were stretched by 1/0.9
    raise ValueError(f"a straight line of {length_m * 1e3:.0f} mm could not be timed within the Panda's limits")


def spline_timing(t: np.ndarray, q: np.ndarray, fractions: Fractions, dt: float = SAMPLE_DT_S) -> tuple[
        np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """A timed joint path (the uproot's IK samples at the plan's times) as a quintic spline at rest at
    both ends, stretched uniformly in time until it is within every limit, sampled every ``dt``.
    Returns times, positions, velocities, accelerations and the stretch factor (1: unchanged)."""
    if len(t) < 3:
        return t, q, np.zeros_like(q), np.zeros_like(q), 1.0
    rest = [(1, np.zeros(7)), (2, np.zeros(7))]
    spline = make_interp_spline(t - t[0], q, k=5, bc_type=(rest, rest), axis=0)
    span = float(t[-1] - t[0])
    tau = np.linspace(0.0, span, max(3, round(span / dt) + 1))
    ratio = max(1.0, float((np.abs(spline(tau, 1)) / fractions.v).max()),
                float(np.sqrt((np.abs(spline(tau, 2)) / fractions.a).max())),
                float(np.cbrt((np.abs(spline(tau, 3)) / fractions.j).max())))
    factor = ratio
    for _ in range(20):
        steps = max(2, int(np.ceil(span * factor / dt - 1e-9)))
        k = steps * dt / span                       # the stretch, rounded up to whole samples
        tk = np.arange(steps + 1) * dt
        tau = np.minimum(tk / k, span)
        qk = spline(tau)
        qk[0], qk[-1] = q[0], q[-1]
        if not check_limits(tk, qk, fractions):
            return tk, qk, spline(tau, 1) / k, spline(tau, 2) / k**2, k
        factor *= 1.05
    raise ValueError("the uproot could not be timed within the Panda's limits")


def rest(q: np.ndarray, duration_s: float, dt: float = SAMPLE_DT_S) -> tuple[np.ndarray, np.ndarray]:
    """Times and positions of the arm standing still at ``q`` for ``duration_s``."""
    n = max(1, round(duration_s / dt))
    return np.arange(n + 1) * dt, np.repeat(np.asarray(q, dtype=float)[None], n + 1, axis=0)


def finite_differences(t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity, acceleration and jerk of samples ``q`` (n, m) at ``t`` (n,): 1!, 2! and 3! times the
    first, second and third divided differences, i.e. the derivative of the polynomial through 2, 3 or
    4 consecutive samples, an average of the true derivative over them at any spacing (so a motion
    within its limits never reads above them). The robot adapter's file check uses the same."""
    h = np.diff(t)[:, None]
    v = np.diff(q, axis=0) / h
    a = np.diff(v, axis=0) / (0.5 * (h[1:] + h[:-1])) if len(v) > 1 else np.zeros((0, q.shape[1]))
    j = np.diff(a, axis=0) / ((h[:-2] + h[1:-1] + h[2:]) / 3.0) if len(a) > 1 else np.zeros((0, q.shape[1]))
    return v, a, j


def check_limits(t: np.ndarray, q: np.ndarray, fractions: Fractions = Fractions()) -> list[str]:
    """The limits a sampled joint trajectory breaks, by finite differences of its positions (an empty
    list: within every one): ``"velocity (joint 2, 2.31 > 2.18 rad/s)"``."""
    bad: list[str] = []
    if not LIMITS.within(q.min(axis=0)) or not LIMITS.within(q.max(axis=0)):
        j = int(np.argmax(np.maximum(LIMITS.lower - q.min(axis=0), q.max(axis=0) - LIMITS.upper)))
        bad.append(f"position (joint {j + 1})")
    if len(t) < 2:
        return bad
    for what, values, lim, unit in zip(("velocity", "acceleration", "jerk"), finite_differences(t, q),
                                       (fractions.v, fractions.a, fractions.j), ("rad/s", "rad/s^2", "rad/s^3"),
                                       strict=True):
        if not len(values):
            continue
        peak = np.abs(values).max(axis=0)
        over = peak / lim
        if over.max() > 1.0 + LIMIT_TOL:
            j = int(np.argmax(over))
            bad.append(f"{what} (joint {j + 1}, {peak[j]:.4g} > {lim[j]:.4g} {unit})")
    return bad
