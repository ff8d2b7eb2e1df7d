"""The uprooting task, engine-free: what the planner commands, what a rollout records, what it costs.

Both engines (PyBullet in ``planning/uproot.py`` over ``sim/``, MuJoCo in ``mjsim/``) simulate this
task; the planner (``planning/mppi.py``) sees only ``UprootEnv``, a ``RolloutEnv`` over either.
Action space (U = 7, ``interface.ACTION_NAMES``)
    ``(vx, vy, vz)`` the TCP's linear velocity in the world frame (m/s) and ``(wx, wy, wz)`` the
    hand's angular velocity about the TCP in the world frame (rad/s), each bounded by the gentle-
    picking limits of ``MppiConfig`` (0.1 m/s, 1 rad/s) and rate-limited by its acceleration
    bounds; then ``grip``, the commanded total squeeze in units of f_safe (``F = grip * f_safe``,
    bounded to ``[0, max_grip_N / f_safe]``). Table III's sigma ``[diag(0.1), 0.05]`` is the noise
    std: 0.1 m/s or rad/s on each twist component, 0.05 f_safe (0.15 N) on the grip.
    The twist is integrated into the flange constraint's *target* pose each control step, so the
    hand's lag behind its target does not accumulate.

Cost per control step (eq. 4-7, weights of ``CostConfig``)
    C_dist   = w_d ||p_EE - p_M|| + w_Mp ||p_G - p_M||                          (eq. 5)
               p_EE the TCP, p_M the centre of the cap's margin (where it is held), p_G the cap's
               start position raised by ``goal_offset_m``
    C_force  = w_f * F if F > f_safe else w_grip * F                             (eq. 6, as the
               text reads it: penalise force *outside* the safe limit; eq. 6 as printed
               penalises force below it, which ``w_grip`` > 0 adds; off by default). The limit is
               ``cost.force_margin`` f_safe: f_safe itself by default, less in the harvesting
               loop (``harvest.plan_force_margin``).
               F is the measured total normal force of the fingers, or the commanded squeeze where
               that is larger (``cost.force_measure``): in the master a cap that slips partly out of
               the fingers feels less than the command; executed open loop on a cap held firmly,
               the same command squeezes it with all of it.
    C_stress = -w_sigma * sigma_VM while attached, -w_sigma * S_y once detached     (eq. 7)
               Held at S_y after failure so that the reward does not vanish at success (the
               literal eq. 7 teaches the planner to hold the root just below yield).
    C_neigh  = w_n * max_n(sigma_VM,n) / S_y + w_nd * (neighbours torn out)       (not in the paper)
               The master holds the target's neighbours; the paper's cost ignores them, so a bend
               may as well push into one and tear it out. The tear-out count (w_nd = 5 per step by
               default) makes sparing them part of the optimum; a single mushroom (the paper's AB
               test) has no neighbours and the paper's cost. The stress share is off by default:
               at w_n = 1 the plan for a 54 mm cap beside a neighbour no longer reached its goal
               within 1.4 s.

Rollouts step the engine at ``mppi.rollout_physics_dt_s`` (2 ms), the master at the paper's 1 ms:
the samples are MPPI's model of the master, as coarse as keeps their stresses within 10% of S_y
of it (tested), and the master that executes the plan is never stepped coarsely.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from .config import Config, ConfigError, MppiConfig
from .mushroom.geometry import margin_height
from .scene import MushroomSpec, Scene

#: Names of the uprooting planner's action dimensions, in order.
ACTION_NAMES: tuple[str, ...] = ("vx", "vy", "vz", "wx", "wy", "wz", "grip")


def twist_grip_sigma(cfg: MppiConfig) -> np.ndarray:
    """Per-dimension noise std (7,) for the twist + grip action space: ``[diag(0.1), 0.05]``."""
    return np.array([cfg.sigma_twist] * 6 + [cfg.sigma_grip], dtype=float)


def twist_grip_bounds(cfg: MppiConfig, grip_low: float, grip_high: float) -> tuple[np.ndarray, np.ndarray]:
    """Action bounds (low, high), each (7,): the configured speed limits and the given grip range."""
    lin, ang = cfg.max_linear_speed_m_s, cfg.max_angular_speed_rad_s
    high = np.array([lin, lin, lin, ang, ang, ang, grip_high], dtype=float)
    low = np.array([-lin, -lin, -lin, -ang, -ang, -ang, grip_low], dtype=float)
    if not grip_low < grip_high:
        raise ValueError(f"grip range [{grip_low}, {grip_high}] is empty")
    return low, high


#: Per-step quantities recorded in every rollout, in this order (the last axis of ``Quantities``).
QUANTITY_NAMES: tuple[str, ...] = (
    "tcp_x", "tcp_y", "tcp_z", "cap_x", "cap_y", "cap_z", "grip_N", "von_mises_Pa", "attached",
    "axial_Pa", "bending_Pa", "torsion_Pa", "tilt_deg", "apex_z",
    "qx", "qy", "qz", "qw",  # the hand's orientation (for waypoints)
    "neighbour_vm_Pa",       # the highest root stress of any other mushroom during the step
    "neighbours_detached",   # how many other mushrooms' roots have failed
    "grip_cmd_N",            # the squeeze the fingers are commanded to (their motors' force limit)
)
Q = {name: i for i, name in enumerate(QUANTITY_NAMES)}
#: Named slices of the quantity row for its vector parts.
TCP = slice(Q["tcp_x"], Q["tcp_z"] + 1)          # the TCP, world frame (m)
CAP = slice(Q["cap_x"], Q["cap_z"] + 1)          # the held point of the cap, world frame (m)
HAND_QUAT = slice(Q["qx"], Q["qw"] + 1)          # the hand's orientation [x, y, z, w]


GRASP_CLEARANCE_M = 0.01   # the hand opens this much wider than the cap before it closes


def grasp_opening_m(spec: MushroomSpec) -> float:
    """Hand opening before closing on ``spec``'s cap."""
    return float(spec.cap_diameter) + GRASP_CLEARANCE_M


def grip_command_N(grip: np.ndarray | float, cfg: Config) -> np.ndarray:
    """Total squeeze (N) of the action's grip component (units of f_safe, bounded to max_grip_N)."""
    return np.clip(grip, 0.0, cfg.mppi.max_grip_N / cfg.gripper.f_safe_N) * cfg.gripper.f_safe_N


def start_grip_N(spec: MushroomSpec, cfg: Config) -> float:
    """The squeeze the master starts closed with (``mppi.initial_grip_N``; 0 derives it).

    Derived: the grip that holds the mushroom's weight with ``initial_grip_safety`` at the cap
    friction ``initial_grip_friction`` (0.3), ``F0 = s m g / mu`` (total normal force of two
    fingers whose friction carries the weight), at most the planner's own force limit
    (``cost.force_margin`` f_safe, where C_force starts); it is what a gripper closes with
    before it knows how the root will give way. Any squeeze beyond it is the plan's choice.
    It depends on the mushroom, never on the case: A (mu 1.0) and B (0.3) start alike. A fixed
    2 N start (the earlier default) already let friction carry half of a 38 mm root's strength at
    mu 0.3 before the planner could loosen it (the root fails 50-120 ms in), so the first steps,
    not the plan, decided between pull and bend for small mushrooms.
    """
    m = cfg.mppi
    if m.initial_grip_N > 0:
        return float(m.initial_grip_N)
    mass = spec.mass_properties(spec.material_config(cfg.mushroom)).mass_kg
    hold = m.initial_grip_safety * mass * cfg.sim.gravity_m_s2 / m.initial_grip_friction
    return float(min(hold, cfg.cost.force_margin * cfg.gripper.f_safe_N))


def grip_height(spec: MushroomSpec) -> float:
    """How far up the stem axis the fingers hold a cap (m): the middle of its margin band, or the
    spec's own ``grip_height_m`` (raised where a rough casing stands close under the finger tips,
    ``motion.pick.casing_grip_height``)."""
    if spec.grip_height_m is not None:
        return float(spec.grip_height_m)
    return spec.stem_height + margin_height(spec.cap_height) / 2.0


def grip_point(spec: MushroomSpec) -> np.ndarray:
    """Where the fingers hold a cap in its bed pose, world frame."""
    return np.asarray(spec.position) + spec.axis * grip_height(spec)


def planning_scene(scene: Scene, target_id: int, radius_m: float = 0.06) -> Scene:
    """The target and the neighbours whose caps lie within ``radius_m`` of it (obstacles)."""
    target = scene.by_id(target_id)
    near = tuple(m for m in scene.mushrooms
                 if m.id == target_id or np.linalg.norm(m.cap_base_centre - target.cap_base_centre) < radius_m)
    return Scene(scene.bed, near)


# ----------------------------------------------------------------------------- cost

@dataclass(frozen=True)
class CostContext:
    """What a cost term needs beside the quantities: the goal, the configuration, the target's S_y."""

    goal: np.ndarray
    cfg: Config
    yield_stress_Pa: float


@dataclass(frozen=True)
class CostTerm:
    """One term of the picking cost (eq. 4), declared once: its name, the ``cost:`` weights it
    reads (a weight of 0 switches its share off), its formula, and the function that evaluates it
    on quantities (..., T, Q) -> (..., T). The total, the planner and the plots are generic over
    ``COST_TERMS``; a new term is one more entry (README, "Extending")."""

    name: str
    label: str                     # for plots and reports
    weights: tuple[str, ...]       # CostConfig fields
    doc: str
    fn: Callable[[np.ndarray, CostContext], np.ndarray]


def _c_dist(q: np.ndarray, ctx: CostContext) -> np.ndarray:
    c = ctx.cfg.cost
    cap = q[..., CAP]
    return c.w_dist * np.linalg.norm(q[..., TCP] - cap, axis=-1) + c.w_goal * np.linalg.norm(ctx.goal - cap, axis=-1)


def _c_force(q: np.ndarray, ctx: CostContext) -> np.ndarray:
    c = ctx.cfg.cost
    grip = q[..., Q["grip_N"]]
    if c.force_measure == "contact_and_command":
        grip = np.maximum(grip, q[..., Q["grip_cmd_N"]])
    return np.where(grip > c.force_margin * ctx.cfg.gripper.f_safe_N, c.w_force * grip, c.w_grip * grip)


def _c_stress(q: np.ndarray, ctx: CostContext) -> np.ndarray:
    s_y = ctx.yield_stress_Pa
    attached = q[..., Q["attached"]] > 0.5
    return -ctx.cfg.cost.w_stress * np.where(attached, np.minimum(q[..., Q["von_mises_Pa"]], s_y), s_y)


def _c_neighbour(q: np.ndarray, ctx: CostContext) -> np.ndarray:
    c = ctx.cfg.cost
    return (c.w_neighbour * q[..., Q["neighbour_vm_Pa"]] / ctx.yield_stress_Pa
            + c.w_neighbour_detach * q[..., Q["neighbours_detached"]])


#: The picking cost's terms (eq. 4: their sum), in the order the plots show them.
COST_TERMS: tuple[CostTerm, ...] = (
    CostTerm("dist", "C_dist (eq. 5)", ("w_dist", "w_goal"),
             "w_d |p_EE - p_M| + w_Mp |p_G - p_M|: the TCP to the held point of the cap, the cap to its goal", _c_dist),
    CostTerm("force", "C_force (eq. 6)", ("w_force", "w_grip"),
             "w_f F above f_safe, w_grip F inside it (F: the measured grip, or the command where larger)", _c_force),
    CostTerm("stress", "C_stress (eq. 7)", ("w_stress",),
             "-w_sigma sigma_VM while attached, -w_sigma S_y once detached", _c_stress),
    CostTerm("neighbour", "C_neigh (neighbours)", ("w_neighbour", "w_neighbour_detach"),
             "w_n max sigma_VM,n / S_y + w_nd (neighbours torn out); not in the paper", _c_neighbour),
)


class CostTerms:
    """The picking cost split into its terms (``COST_TERMS``), each (..., T); ``terms.dist`` etc."""

    def __init__(self, values: dict[str, np.ndarray]) -> None:
        self.values = values

    def __getattr__(self, name: str) -> np.ndarray:
        values = self.__dict__.get("values", {})
        if name in values:
            return values[name]
        raise AttributeError(name)

    @property
    def total(self) -> np.ndarray:
        parts = list(self.values.values())
        return np.sum(parts, axis=0) if parts else np.zeros(0)


def picking_cost(q: np.ndarray, goal: np.ndarray, cfg: Config, yield_stress_Pa: float) -> CostTerms:
    """Eq. 4-7 on quantities ``q`` (..., T, Q), vectorised over any leading batch axes."""
    ctx = CostContext(np.asarray(goal, dtype=float), cfg, float(yield_stress_Pa))
    return CostTerms({term.name: term.fn(q, ctx) for term in COST_TERMS})


# ----------------------------------------------------------------------------- the engines

@dataclass(frozen=True)
class FailureRecord:
    """The root's state at the physics step it failed (eq. 3)."""

    time_s: float
    axial_Pa: float      # N / A
    bending_Pa: float    # |M_b| c / I
    torsion_Pa: float    # sqrt(3) |T| c / J
    von_mises_Pa: float
    tilt_deg: float      # stem axis against its rest axis
    apex_rise_m: float   # rise of the cap apex above its bed pose



class UprootMaster(Protocol):
    """What ``UprootEnv`` and the planner need of an engine's master simulation of the task."""

    cfg: Config
    goal: np.ndarray
    start_grip_N: float

    def rollouts(self, actions: np.ndarray) -> np.ndarray:
        """Quantities (K, T, Q) of action sequences (K, T, 7) from the current state."""
        ...


# ----------------------------------------------------------------------------- the RolloutEnv

@dataclass
class RolloutTimes:
    """Where the rollout time goes, summed over updates (s)."""

    rollout_s: float = 0.0   # wall time inside the env, workers or in-process
    stepping_s: float = 0.0  # the busiest worker's simulation time (or in-process simulation)
    failure_s: float = 0.0   # resuming samples whose root failed (MuJoCo's batched scheme)
    sync_s: float = 0.0      # bringing the rollouts to the master's state
    ipc_s: float = 0.0       # inter-process traffic and waiting
    cost_s: float = 0.0      # cost evaluation
    updates: int = 0

    def split(self) -> dict[str, float]:
        """The timing split as ``plan.json`` reports it (s)."""
        return {"rollouts": self.rollout_s, "stepping": self.stepping_s, "failure_handling": self.failure_s,
                "state_sync": self.sync_s, "inter_process": self.ipc_s, "cost": self.cost_s}


@dataclass
class UprootEnv:
    """The ``RolloutEnv`` of the uprooting task over a master of either engine (``UprootMaster``)."""

    master: Any                 # an UprootMaster; its ``yield_stress_Pa`` weighs C_stress
    pool: Any = None            # a worker pool with ``run(actions) -> (quantities, timing)``, or None
    times: RolloutTimes = field(default_factory=RolloutTimes)
    last_quantities: np.ndarray | None = None
    last_terms: CostTerms | None = None

    @property
    def action_dim(self) -> int:
        return 7

    @property
    def action_low(self) -> np.ndarray:
        m = self.master.cfg.mppi
        return np.array([-m.max_linear_speed_m_s] * 3 + [-m.max_angular_speed_rad_s] * 3 + [0.0])

    @property
    def action_high(self) -> np.ndarray:
        m, g = self.master.cfg.mppi, self.master.cfg.gripper
        return np.array([m.max_linear_speed_m_s] * 3 + [m.max_angular_speed_rad_s] * 3 + [m.max_grip_N / g.f_safe_N])

    def rollout(self, actions: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        if self.pool is None:
            q = self.master.rollouts(np.asarray(actions))
            split = getattr(self.master, "last_rollout_split", None)
            if split is None:
                self.times.stepping_s += time.perf_counter() - t0
            else:  # an engine that times its own parts (MuJoCo: stepping, failures, state sync)
                self.times.stepping_s += split["stepping_s"]
                self.times.failure_s += split["failure_s"]
                self.times.sync_s += split["sync_s"]
        else:
            q, split = self.pool.run(np.asarray(actions))
            self.times.stepping_s += split["worker_busy_s"]
            self.times.sync_s += split["sync_s"]
            self.times.ipc_s += split["ipc_s"]
        t1 = time.perf_counter()
        terms = picking_cost(q, self.master.goal, self.master.cfg, self.master.yield_stress_Pa)
        self.times.cost_s += time.perf_counter() - t1
        self.times.rollout_s += time.perf_counter() - t0
        self.times.updates += 1
        self.last_quantities, self.last_terms = q, terms
        return terms.total


def resolve_workers(requested: int) -> int:
    """0 means one worker per CPU core; 1 means roll out in the master's process."""
    if requested < 0:
        raise ConfigError(f"--workers = {requested}: must be >= 0")
    return (os.cpu_count() or 1) if requested == 0 else requested


def initial_plan(cfg: Config, grip_N: float) -> np.ndarray:
    """The mean plan MPPI starts from: hold still, keep the start grip ``grip_N``."""
    plan = np.zeros((cfg.mppi.horizon, 7))
    plan[:, 6] = grip_N / cfg.gripper.f_safe_N
    return plan
