"""Time parameterisation of arm motions within the Panda's velocity and acceleration limits.

Three kinds of segment make a pick:
- free-space paths (RRT-Connect's joint waypoints): each straight joint-space piece gets a
  synchronised trapezoidal profile ``q(s)``, ``s`` in [0, 1], whose peak ``ds/dt`` and ``d2s/dt2``
  are the largest every joint allows (``v_j / |dq_j|``, ``a_j / |dq_j|``), so no joint exceeds its
  limits; the arm stops at each waypoint (simple, and the simplified paths have few);
- straight Cartesian moves (descent onto the cap, lift): dense IK samples along the line, timed by a
  trapezoid in the path parameter at the configured TCP speed, slowed further if a joint would
  exceed its limits (first-order bound ``|dq/ds| ds/dt <= v_j``, ``|dq/ds| d2s/dt2 <= a_j``);
- the uprooting segment: IK of the plan's poses at the plan's own times, checked against the joint
  velocity limits and stretched uniformly if it breaks them (it reports the factor).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from ..panda import LIMITS


@dataclass
class Segment:
    """A timed piece of a pick: joint positions and velocities at ``t`` (s from the segment's start)
    and what the hand does during it."""

    name: str
    t: np.ndarray                     # (n,)
    q: np.ndarray                     # (n, 7)
    qd: np.ndarray                    # (n, 7)
    grip_N: np.ndarray | None = None  # (n,) total squeeze commanded along the segment, None: unchanged
    open_to_m: float | None = None    # open the hand to this width at the segment's start
    hold_s: float = 0.0               # wait at the end (hand settling, a drop)
    notes: dict[str, float] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1]) + self.hold_s


def trapezoid(distance: float, v_max: float, a_max: float) -> float:
    """Shortest time to cover ``distance`` from rest to rest under speed ``v_max`` and acceleration ``a_max``."""
    if distance <= 0.0:
        return 0.0
    if distance >= v_max * v_max / a_max:
        return distance / v_max + v_max / a_max
    return 2.0 * np.sqrt(distance / a_max)


def trapezoid_profile(t: np.ndarray, duration: float, v_max: float, a_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Path parameter ``s`` in [0, 1] and ``ds/dt`` of the rest-to-rest trapezoid of unit length."""
    if duration <= 0.0:
        return np.ones_like(t), np.zeros_like(t)
    t_acc = min(v_max / a_max, duration / 2.0)
    v = a_max * t_acc
    s = np.where(t < t_acc, 0.5 * a_max * t**2,
                 np.where(t < duration - t_acc, 0.5 * a_max * t_acc**2 + v * (t - t_acc),
                          1.0 - 0.5 * a_max * np.maximum(duration - t, 0.0) ** 2))
    sd = np.where(t < t_acc, a_max * t, np.where(t < duration - t_acc, v, a_max * np.maximum(duration - t, 0.0)))
    return np.clip(s, 0.0, 1.0), sd


def time_joint_path(path: np.ndarray, dt: float, speed_fraction: float, accel_fraction: float) -> tuple[
        np.ndarray, np.ndarray, np.ndarray]:
    """Times, positions and velocities sampled every ``dt`` along a piecewise-linear joint path."""
    vel, acc = LIMITS.velocity * speed_fraction, LIMITS.acceleration * accel_fraction
    ts, qs, qds = [np.zeros(1)], [path[:1]], [np.zeros((1, 7))]
    t0 = 0.0
    for qa, qb in itertools.pairwise(path):
        dq = qb - qa
        d = np.abs(dq)
        if d.max() < 1e-9:
            continue
        moving = d > 1e-9
        v_s = float(np.min(vel[moving] / d[moving]))
        a_s = float(np.min(acc[moving] / d[moving]))
        duration = trapezoid(1.0, v_s, a_s)
        t = np.arange(dt, duration + dt, dt)
        t[-1] = min(t[-1], duration)
        s, sd = trapezoid_profile(t, duration, v_s, a_s)
        ts.append(t0 + t)
        qs.append(qa + s[:, None] * dq)
        qds.append(sd[:, None] * dq)
        t0 += duration
    return np.concatenate(ts), np.concatenate(qs), np.concatenate(qds)


def time_dense_path(qs: np.ndarray, length_m: float, dt: float, speed_m_s: float, accel_m_s2: float,
                    speed_fraction: float = 1.0, accel_fraction: float = 1.0) -> tuple[np.ndarray, np.ndarray,
                                                                                         np.ndarray]:
    """Time a dense joint path ``qs`` (IK samples of a straight TCP line of ``length_m``, evenly
    spaced) rest to rest at the TCP speed and acceleration, within the joint limits."""
    n = len(qs)
    s_grid = np.linspace(0.0, 1.0, n)
    dq_ds = np.abs(np.gradient(qs, s_grid, axis=0)).max(axis=0) if n > 1 else np.zeros(7)
    v_s, a_s = speed_m_s / max(length_m, 1e-9), accel_m_s2 / max(length_m, 1e-9)
    moving = dq_ds > 1e-9
    if moving.any():
        v_s = min(v_s, float(np.min(LIMITS.velocity[moving] * speed_fraction / dq_ds[moving])))
        a_s = min(a_s, float(np.min(LIMITS.acceleration[moving] * accel_fraction / dq_ds[moving])))
    duration = trapezoid(1.0, v_s, a_s)
    t = np.arange(0.0, duration + dt, dt)
    t[-1] = min(t[-1], duration)
    s, sd = trapezoid_profile(t, duration, v_s, a_s)
    q = np.stack([np.interp(s, s_grid, qs[:, j]) for j in range(7)], axis=1)
    slope = np.stack([np.interp(s, s_grid, np.gradient(qs[:, j], s_grid)) for j in range(7)], axis=1) if n > 1 \
        else np.zeros((len(t), 7))
    return t, q, slope * sd[:, None]


def stretch_to_limits(t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Stretch a timed joint path uniformly until no joint exceeds its velocity or (finite-
    difference) acceleration limit; a stretch by k divides velocities by k and accelerations by k^2.
    Returns the new times, the velocities and the stretch factor (1: unchanged)."""
    if len(t) < 3:
        return t, np.zeros_like(q), 1.0
    qd = np.gradient(q, t, axis=0)
    qdd = np.diff(qd, axis=0) / np.diff(t)[:, None]
    factor = max(1.0, float((np.abs(qd) / LIMITS.velocity).max()),
                 float(np.sqrt((np.abs(qdd) / LIMITS.acceleration).max())))
    return t * factor, qd / factor, factor


def check_limits(t: np.ndarray, q: np.ndarray, qd: np.ndarray, tol: float = 1e-3) -> list[str]:
    """The limits a timed joint trajectory breaks (position, velocity, finite-difference acceleration)."""
    bad: list[str] = []
    if not LIMITS.within(q.min(axis=0)) or not LIMITS.within(q.max(axis=0)):
        bad.append("position")
    if (np.abs(qd) > LIMITS.velocity * (1 + tol)).any():
        bad.append("velocity")
    if len(t) > 2:
        acc = np.abs(np.diff(qd, axis=0)) / np.diff(t)[:, None]
        if (acc > LIMITS.acceleration * (1 + 0.05)).any():
            bad.append("acceleration")
    return bad
