"""The uprooting task: PyBullet rollouts of the gripper on a mushroom, and the picking cost.

This module is the only place where the planner's abstract actions meet the engine. The MPPI
planner (``mppi.py``) sees only ``UprootEnv``, a ``RolloutEnv``.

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
               penalises force below it, which ``w_grip`` > 0 adds; off by default).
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

import contextlib
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import Config, ConfigError
from ..mushroom.geometry import margin_height
from ..mushroom.model import root_stress
from ..scene import Scene
from ..sim.bullet import Pose
from ..sim.gripper import TCP_OFFSET_M, tcp_of, top_down
from ..sim.mushroom import SimMushroom
from ..sim.transforms import quat_from_rotvec, quat_mul, z_axis
from ..sim.world import BedSim, SimState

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


GRASP_CLEARANCE_M = 0.01   # the hand opens this much wider than the cap before it closes


def grasp_opening_m(spec) -> float:  # type: ignore[no-untyped-def]
    """Hand opening before closing on ``spec``'s cap."""
    return float(spec.cap_diameter) + GRASP_CLEARANCE_M


def grip_command_N(grip: np.ndarray | float, cfg: Config) -> np.ndarray:
    """Total squeeze (N) of the action's grip component (units of f_safe, bounded to max_grip_N)."""
    return np.clip(grip, 0.0, cfg.mppi.max_grip_N / cfg.gripper.f_safe_N) * cfg.gripper.f_safe_N


def start_grip_N(spec, cfg: Config) -> float:  # type: ignore[no-untyped-def]
    """The squeeze the master starts closed with (``mppi.initial_grip_N``; 0 derives it).

    Derived: the grip that holds the mushroom's weight with ``initial_grip_safety`` at the cap
    friction ``initial_grip_friction`` (0.3), ``F0 = s m g / mu`` (total normal force of two
    fingers whose friction carries the weight), at most f_safe; it is what a gripper closes with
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
    return float(min(hold, cfg.gripper.f_safe_N))


def grip_height(spec) -> float:  # type: ignore[no-untyped-def]
    """How far up the stem axis the fingers hold a cap: the middle of its margin band (m)."""
    return spec.stem_height + margin_height(spec.cap_height) / 2.0


def grip_point(spec) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Where the fingers hold a cap in its bed pose, world frame."""
    return np.asarray(spec.position) + spec.axis * grip_height(spec)


def planning_scene(scene: Scene, target_id: int, radius_m: float = 0.06) -> Scene:
    """The target and the neighbours whose caps lie within ``radius_m`` of it (obstacles)."""
    target = scene.by_id(target_id)
    near = tuple(m for m in scene.mushrooms
                 if m.id == target_id or np.linalg.norm(m.cap_base_centre - target.cap_base_centre) < radius_m)
    return Scene(scene.bed, near)


@dataclass
class EnvState:
    """Everything needed to continue a rollout from the master: the simulation state and the
    planner-side command memory (last twist, for the acceleration bound)."""

    sim: SimState
    twist: np.ndarray


class UprootSim:
    """One engine instance of the uprooting task (the master, or a rollout worker's copy)."""

    def __init__(self, scene: Scene, target_id: int, cfg: Config) -> None:
        self.cfg, self.scene, self.target_id = cfg, scene, target_id
        self.sim = BedSim(scene, cfg)
        self.mushroom: SimMushroom = self.sim.mushroom(target_id)
        spec = self.mushroom.spec
        yaw = float(Rotation.from_quat(spec.orientation).as_euler("xyz")[2])
        grasp = top_down(grip_point(spec), yaw)
        if grasp_opening_m(spec) > cfg.gripper.max_opening_m:
            raise ConfigError(f"mushroom {target_id}: cap_diameter = {spec.cap_diameter} m does not fit the "
                              f"gripper's {cfg.gripper.max_opening_m} m opening with 1 cm to spare")
        self.gripper = self.sim.add_gripper(grasp, opening_m=grasp_opening_m(spec))
        self.index = self.sim.mushrooms.index(self.mushroom)
        self._grip_height = grip_height(spec)
        self._neighbour_vm = 0.0
        self.goal = grip_point(spec) + np.array([0.0, 0.0, cfg.cost.goal_offset_m])
        self.twist = np.zeros(6)
        self.start_grip_N = start_grip_N(spec, cfg)
        dt = cfg.sim.control_dt_s
        self._dv = np.array([cfg.mppi.max_linear_accel_m_s2] * 3 + [cfg.mppi.max_angular_accel_rad_s2] * 3) * dt
        self._vmax = np.array([cfg.mppi.max_linear_speed_m_s] * 3 + [cfg.mppi.max_angular_speed_rad_s] * 3)

    # -- start state
    def close_on_cap(self, grip_N: float | None = None, settle_s: float = 0.3) -> None:
        """The master's start: the gripper closed on the target cap at ``start_grip_N``; an explicit
        ``grip_N`` is for a sim without rollout workers (they always close at ``start_grip_N``)."""
        self.gripper.close(self.start_grip_N if grip_N is None else grip_N)
        self.sim.settle(settle_s)

    # -- state
    def save(self) -> EnvState:
        return EnvState(self.sim.save(), self.twist.copy())

    def restore(self, state: EnvState) -> None:
        self.sim.restore(state.sim)
        self.twist = state.twist.copy()

    def discard(self, state: EnvState) -> None:
        self.sim.discard(state.sim)

    # -- stepping
    def apply(self, action: np.ndarray) -> np.ndarray:
        """One control step under ``action`` (7,); returns the step's quantities (QUANTITY_NAMES)."""
        cfg = self.cfg
        dt = cfg.sim.control_dt_s
        want = np.clip(np.asarray(action[:6], dtype=float), -self._vmax, self._vmax)
        self.twist = self.twist + np.clip(want - self.twist, -self._dv, self._dv)
        target = self.gripper.target
        tcp = target.position + TCP_OFFSET_M * z_axis(target.orientation) + self.twist[:3] * dt
        orn = quat_mul(quat_from_rotvec(self.twist[3:] * dt), target.orientation)
        flange = tcp - TCP_OFFSET_M * z_axis(orn)
        grip = float(grip_command_N(action[6], cfg))
        if abs(grip - self.gripper.grip_force_N) > 1e-9:
            self.gripper.close(grip)
        log = self.sim.step_control(Pose(flange, orn))
        self._neighbour_vm = float(np.delete(log.von_mises_Pa, self.index).max(initial=0.0))
        return self.quantities()

    def quantities(self) -> np.ndarray:
        m, g = self.mushroom, self.gripper
        out = np.zeros(len(QUANTITY_NAMES))
        hand = g.pose()
        out[0:3] = tcp_of(hand)
        root, axis, tilt = m.axis_state()
        out[3:6] = root + self._grip_height * axis
        out[Q["grip_N"]] = float(self.sim.grip_forces(self.target_id).sum())
        if m.attached:
            w = m.root_wrench()
            axial, bending, torsion, vm = root_stress(w.axial_N, w.bending_Nm, w.torque_Nm, m.spec.stem_diameter)
            out[Q["von_mises_Pa"]], out[Q["attached"]] = float(vm), 1.0
            out[Q["axial_Pa"]], out[Q["bending_Pa"]], out[Q["torsion_Pa"]] = float(axial), float(bending), \
                float(torsion)
        out[Q["tilt_deg"]] = tilt
        out[Q["apex_z"]] = float((root + m.apex_height_m * axis)[2])
        out[Q["qx"]:Q["qw"] + 1] = hand.orientation
        out[Q["neighbour_vm_Pa"]] = self._neighbour_vm
        out[Q["neighbours_detached"]] = sum(not n.attached for i, n in enumerate(self.sim.mushrooms) if i != self.index)
        out[Q["grip_cmd_N"]] = g.grip_force_N
        return out

    def rollouts(self, actions: np.ndarray) -> np.ndarray:
        """Quantities (k, T, Q) of each action sequence (k, T, 7) from the current state, stepped
        at ``mppi.rollout_physics_dt_s``: the samples are MPPI's model and may be coarser than
        the master, which executes (and so plans) at ``sim.physics_dt_s``."""
        start = self.save()
        k, horizon, _ = actions.shape
        out = np.zeros((k, horizon, len(QUANTITY_NAMES)))
        dt = self.cfg.mppi.rollout_physics_dt_s or self.cfg.sim.physics_dt_s
        try:
            with self.sim.time_step(dt):
                for i in range(k):
                    self.restore(start)
                    for t in range(horizon):
                        out[i, t] = self.apply(actions[i, t])
        finally:
            self.restore(start)
            self.discard(start)
        return out

    def close(self) -> None:
        self.sim.close()


# ----------------------------------------------------------------------------- cost

@dataclass(frozen=True)
class CostTerms:
    """The picking cost (eq. 4) split into its terms, each (..., T)."""

    dist: np.ndarray
    force: np.ndarray
    stress: np.ndarray
    neighbour: np.ndarray

    @property
    def total(self) -> np.ndarray:
        return self.dist + self.force + self.stress + self.neighbour


def picking_cost(q: np.ndarray, goal: np.ndarray, cfg: Config, yield_stress_Pa: float) -> CostTerms:
    """Eq. 4-7 on quantities ``q`` (..., T, Q), vectorised over any leading batch axes."""
    c = cfg.cost
    tcp, cap = q[..., 0:3], q[..., 3:6]
    dist = c.w_dist * np.linalg.norm(tcp - cap, axis=-1) + c.w_goal * np.linalg.norm(goal - cap, axis=-1)
    grip = q[..., Q["grip_N"]]
    if c.force_measure == "contact_and_command":
        grip = np.maximum(grip, q[..., Q["grip_cmd_N"]])
    force = np.where(grip > cfg.gripper.f_safe_N, c.w_force * grip, c.w_grip * grip)
    attached = q[..., Q["attached"]] > 0.5
    stress = -c.w_stress * np.where(attached, np.minimum(q[..., Q["von_mises_Pa"]], yield_stress_Pa),
                                    yield_stress_Pa)
    neighbour = (c.w_neighbour * q[..., Q["neighbour_vm_Pa"]] / yield_stress_Pa
                 + c.w_neighbour_detach * q[..., Q["neighbours_detached"]])
    return CostTerms(dist, force, stress, neighbour)


# ----------------------------------------------------------------------------- workers

class WorkerError(RuntimeError):
    """A rollout worker died or stopped answering."""


def _worker_main(conn: Connection, scene: Scene, target_id: int, cfg: Config) -> None:
    """A rollout worker: its own engine copy of the master, kept in step by replaying the
    master's executed actions from the same start (the engine is deterministic, and an
    in-memory restore is exact), then rolling out its share of the samples."""
    usim = UprootSim(scene, target_id, cfg)
    usim.close_on_cap()
    shadow = usim.save()
    try:
        while True:
            msg = conn.recv()
            if msg is None:
                break
            executed, expected, actions = msg
            t0 = time.perf_counter()
            if len(executed):
                usim.restore(shadow)
                for a in executed:
                    q = usim.apply(a)
                usim.discard(shadow)
                shadow = usim.save()
                if np.abs(q - expected).max() > 1e-9:
                    conn.send(("desync", float(np.abs(q - expected).max())))
                    continue
            else:
                usim.restore(shadow)
            t_sync = time.perf_counter() - t0
            t0 = time.perf_counter()
            q = usim.rollouts(actions)
            conn.send((q, t_sync, time.perf_counter() - t0))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        usim.close()


class WorkerPool:
    """K rollouts spread over W processes, each with one engine instance.

    Synchronisation: every worker holds a shadow copy of the master, built the same way. With
    each batch the master sends the actions it executed since the last batch (and the
    quantities they gave); the worker replays them on its shadow and checks it arrived at the
    master's state (``WorkerError`` if not), then rolls out its share from there. A PyBullet
    state file would be the other way, but restoring one into a client with another history
    did not reproduce the master (8 kPa of root stress apart after a detaching rollout)."""

    def __init__(self, scene: Scene, target_id: int, cfg: Config, workers: int, timeout_s: float = 120.0) -> None:
        ctx = mp.get_context("spawn")
        self.timeout_s = timeout_s
        self.procs: list[Any] = []
        self.conns: list[Connection] = []
        self.executed: list[np.ndarray] = []
        self.expected: np.ndarray | None = None
        try:
            for _ in range(workers):
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker_main, args=(child, scene, target_id, cfg), daemon=True)
                proc.start()
                child.close()  # the worker holds its end; ours would keep the pipe open
                self.procs.append(proc)
                self.conns.append(parent)
        except BaseException:
            self.close()
            raise

    def record(self, action: np.ndarray, quantities: np.ndarray) -> None:
        """The master executed ``action`` and arrived at ``quantities``."""
        self.executed.append(np.asarray(action, dtype=float).copy())
        self.expected = quantities.copy()

    def _receive(self, i: int) -> Any:
        conn = self.conns[i]
        deadline = time.monotonic() + self.timeout_s
        while not conn.poll(0.05):
            if not self.procs[i].is_alive():
                raise WorkerError(f"rollout worker {i} died (exit code {self.procs[i].exitcode})")
            if time.monotonic() > deadline:
                raise WorkerError(f"rollout worker {i} gave no answer within {self.timeout_s:.0f} s")
        try:
            return conn.recv()
        except (EOFError, OSError):
            raise WorkerError(f"rollout worker {i} died (exit code {self.procs[i].exitcode})") from None

    def run(self, actions: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
        """Quantities (K, T, Q) for ``actions`` (K, T, U); timing split in the second value."""
        t0 = time.perf_counter()
        chunks = np.array_split(np.arange(len(actions)), len(self.conns))
        executed = np.asarray(self.executed)
        for i, (conn, idx) in enumerate(zip(self.conns, chunks, strict=True)):
            try:
                conn.send((executed, self.expected, actions[idx]))
            except (BrokenPipeError, OSError):
                self.procs[i].join(timeout=1)
                raise WorkerError(f"rollout worker {i} died (exit code {self.procs[i].exitcode})") from None
        self.executed = []
        parts, busy, sync = [], [], []
        for i in range(len(self.conns)):
            reply = self._receive(i)
            if isinstance(reply[0], str):
                raise WorkerError(f"rollout worker {i} lost step with the master (state differs by {reply[1]:.3g})")
            q, t_sync, t_roll = reply
            parts.append(q)
            sync.append(t_sync)
            busy.append(t_roll)
        wall = time.perf_counter() - t0
        # The slowest worker bounds the batch; ipc_s is what the wall time leaves beside the
        # largest sync and busy times (an estimate: the two maxima may be different workers).
        return np.concatenate(parts), {"sync_s": max(sync), "worker_busy_s": max(busy),
                                       "ipc_s": max(0.0, wall - max(sync) - max(busy))}

    def close(self) -> None:
        for conn in self.conns:
            with contextlib.suppress(BrokenPipeError, OSError):
                conn.send(None)
        for proc in self.procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)
        for conn in self.conns:
            conn.close()


# ----------------------------------------------------------------------------- the RolloutEnv

@dataclass
class RolloutTimes:
    """Where the rollout time goes, summed over updates (s)."""

    rollout_s: float = 0.0   # wall time inside the env, workers or in-process
    stepping_s: float = 0.0  # the busiest worker's simulation time (or in-process simulation)
    sync_s: float = 0.0      # workers replaying the master's executed steps
    ipc_s: float = 0.0       # inter-process traffic and waiting
    cost_s: float = 0.0      # cost evaluation
    updates: int = 0


@dataclass
class UprootEnv:
    """The ``RolloutEnv`` of the uprooting task over a master ``UprootSim``."""

    master: UprootSim
    pool: WorkerPool | None = None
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
            self.times.stepping_s += time.perf_counter() - t0
        else:
            q, split = self.pool.run(np.asarray(actions))
            self.times.stepping_s += split["worker_busy_s"]
            self.times.sync_s += split["sync_s"]
            self.times.ipc_s += split["ipc_s"]
        t1 = time.perf_counter()
        terms = picking_cost(q, self.master.goal, self.master.cfg, self.master.mushroom.material.yield_stress_Pa)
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
