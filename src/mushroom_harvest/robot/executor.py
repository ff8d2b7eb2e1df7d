"""The executor seam: what the harvesting loop asks of a robot, engine-free.

The loop plans a pick as timed joint segments (``motion.trajectory.Segment``: 1 kHz samples of q,
qd, qdd, the squeeze along them, the hand's opening, a wait at the end) and hands them to an
``Executor``, which runs them and reports what its sensors read (``Sensed``). Two implement it:

- ``robot.world.RealWorld`` (``harvest --executor sim``, the default): the simulated cell, which
  tracks the samples with the Panda under joint position control and is judged from its ground truth;
- ``PlanOnly`` (``harvest --executor export``): runs nothing; it keeps the arm where each pick's
  last sample leaves it, so that the next pick is planned from there, and the loop writes every
  pick's ``trajectory.json`` for a robot stack to run (``robot/franka.py`` runs one on a Panda).

A real-robot executor is a third class with the same four members; it would stream the samples
to the arm at 1 kHz (libfranka's rate) and read the Franka's joint state, its external-force
estimate and the hand's width (and fingertip force sensors, which the Franka Hand does not have).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True)
class Sensed:
    """One reading of the robot's own sensors (world frame, SI units).

    ``flange_force_N`` is the external force on the flange beyond the hand's own weight (what a
    Franka estimates from its joint torques as ``O_F_ext_hat_K``; the simulation reads the hand's
    mount directly): a held mushroom pulls it down by its weight, a root that holds by far more."""

    t_s: float
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    tau_Nm: np.ndarray
    flange_force_N: np.ndarray
    width_m: float
    finger_force_N: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {"t_s": round(self.t_s, 4), "width_mm": round(self.width_m * 1e3, 2),
                "finger_force_N": [round(float(f), 3) for f in self.finger_force_N],
                "flange_force_N": [round(float(f), 3) for f in self.flange_force_N]}


@dataclass
class ExecutionLog:
    """What the robot recorded during some executed segments (its own sensing only)."""

    sim_s: float = 0.0
    max_tracking_error_rad: float = 0.0
    grip_trace: list[tuple[float, float]] = field(default_factory=list)  # (t, both fingertip sensors' sum)


class Executor(Protocol):
    """A robot the loop can run a pick on."""

    @property
    def time_s(self) -> float:
        """The robot's clock (s)."""

    @property
    def commanded_q(self) -> np.ndarray:
        """The last joint positions commanded (rad): the next segment starts exactly there (the
        measured ones differ by the tracking error, and a real controller rejects the jump)."""

    def sense(self) -> Sensed:
        """The robot's sensors now."""

    def execute(self, segments: Sequence[Any], log: ExecutionLog, frame: Callable[[], None] | None = None,
                sensed: dict[str, Any] | None = None) -> list[tuple[str, float]]:
        """Run ``segments`` one after another (open the hand at a segment's start where it says so,
        track its samples with its squeeze, wait ``hold_s`` at its end); put the readings after the
        lift and just before the drop into ``sensed`` (a robot that senses); return each segment's
        start time."""


class PlanOnly:
    """An executor that runs nothing (``harvest --executor export``): the arm is taken to be where
    each segment's last sample leaves it, the clock advances by the segments' durations, and the
    sensors read that configuration at rest with the hand open and unloaded (it fills no ``sensed``
    readings: there is nothing to sense)."""

    def __init__(self, q_rad: np.ndarray, opening_m: float) -> None:
        self.q = np.asarray(q_rad, dtype=float).copy()
        self.opening_m = opening_m
        self._t = 0.0

    @property
    def time_s(self) -> float:
        return self._t

    @property
    def commanded_q(self) -> np.ndarray:
        return self.q.copy()

    def sense(self) -> Sensed:
        zero = np.zeros(7)
        return Sensed(self._t, self.q.copy(), zero, zero.copy(), np.zeros(3), self.opening_m, np.zeros(2))

    def execute(self, segments: Sequence[Any], log: ExecutionLog, frame: Callable[[], None] | None = None,
                sensed: dict[str, Any] | None = None) -> list[tuple[str, float]]:
        marks = []
        for seg in segments:
            marks.append((seg.name, self._t))
            self._t += seg.duration_s
            log.sim_s += seg.duration_s
            self.q = np.asarray(seg.q[-1], dtype=float).copy()
        return marks
