"""Collision-free joint-space paths with OMPL's RRT-Connect (the paper used MoveIt!, whose default
planner is OMPL's RRT-Connect).

The state space is the Panda's 7 joints within their limits; a state is valid when the arm model
(``model.ArmModel``) at it keeps ``collision_margin_m`` from the casing and every known mushroom.
OMPL checks motions between states every 0.02 rad (``DENSE_STEP_RAD``); the solution is shortened by
OMPL's path simplifier and then checked again, densely, before it is returned.
"""

from __future__ import annotations

import itertools

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from ..panda import LIMITS
from ..sim.arm import ArmModel, UnreachableError

ou.setLogLevel(ou.LogLevel.LOG_WARN)
_seeded: list[int] = []


def seed_ompl(seed: int) -> None:
    """OMPL's random generator takes one seed per process, before its first use; later calls keep it."""
    if not _seeded:
        ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)
        _seeded.append(seed)


DENSE_STEP_RAD = 0.02


def check_segment(model: ArmModel, qa: np.ndarray, qb: np.ndarray, step_rad: float = DENSE_STEP_RAD,
                  opening_m: float | None = None) -> list[str]:
    """Collisions along the straight joint-space segment qa -> qb (checked every ``step_rad``)."""
    n = max(2, int(np.ceil(np.max(np.abs(qb - qa)) / step_rad)) + 1)
    for s in np.linspace(0.0, 1.0, n):
        hits = model.collisions(qa + s * (qb - qa), opening_m)
        if hits:
            return hits
    return []


def plan_joint_path(model: ArmModel, start: np.ndarray, goal: np.ndarray, time_s: float,
                    opening_m: float | None = None) -> np.ndarray:
    """A collision-free path (n, 7) from ``start`` to ``goal``; raises UnreachableError with the reason."""
    for name, q in (("start", start), ("goal", goal)):
        if not LIMITS.within(q):
            raise UnreachableError(f"the {name} configuration leaves the Panda's joint limits")
        hits = model.collisions(q, opening_m)
        if hits:
            raise UnreachableError(f"the {name} configuration is in collision ({', '.join(hits)})")
    if not check_segment(model, start, goal, opening_m=opening_m):
        return np.stack([start, goal])
    space = ob.RealVectorStateSpace(7)
    bounds = ob.RealVectorBounds(7)
    for j in range(7):
        bounds.setLow(j, float(LIMITS.lower[j]))
        bounds.setHigh(j, float(LIMITS.upper[j]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)
    setup.setStateValidityChecker(lambda s: model.valid(np.array([s[j] for j in range(7)]), opening_m))
    info = setup.getSpaceInformation()
    # OMPL's resolution is a fraction of the space's extent: check motions every DENSE_STEP_RAD
    info.setStateValidityCheckingResolution(DENSE_STEP_RAD / info.getMaximumExtent())
    a, b = space.allocState(), space.allocState()
    for j in range(7):
        a[j], b[j] = float(start[j]), float(goal[j])
    setup.setStartAndGoalStates(a, b)
    setup.setPlanner(og.RRTConnect(info))
    solved = setup.solve(time_s)
    if not setup.haveExactSolutionPath():
        raise UnreachableError(f"RRT-Connect found no collision-free path in {time_s} s ({solved})")
    setup.simplifySolution(min(1.0, time_s))
    path = setup.getSolutionPath()
    out = np.array([[path.getState(i)[j] for j in range(7)] for i in range(path.getStateCount())])
    for qa, qb in itertools.pairwise(out):
        hits = check_segment(model, qa, qb, opening_m=opening_m)
        if hits:
            raise UnreachableError(f"RRT-Connect's path collides when checked densely ({', '.join(hits)})")
    return out
