"""The uprooting task in PyBullet: the gripper on a mushroom in ``sim/``, and rollout workers.

The task itself (action space, recorded quantities, the picking cost eq. 4-7, ``UprootEnv``) is
engine-free and lives in ``mushroom_harvest.task``; this module is its PyBullet engine, the
MuJoCo engine is ``mushroom_harvest.mjsim``. Its names are re-exported here for its users.

Rollouts step the engine at ``mppi.rollout_physics_dt_s`` (2 ms), the master at the paper's 1 ms:
the samples are MPPI's model of the master, as coarse as keeps their stresses within 10% of S_y
of it (tested), and the master that executes the plan is never stepped coarsely.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import Config, ConfigError
from ..hand import TCP_OFFSET_M, tcp_of, top_down
from ..mushroom.model import root_stress
from ..scene import Scene
from ..sim.bullet import Pose
from ..sim.mushroom import SimMushroom
from ..sim.transforms import quat_from_rotvec, quat_mul, z_axis
from ..sim.world import BedSim, SimState
from ..task import (  # noqa: F401  (the task's names, re-exported for the PyBullet engine's users)
    CAP,
    GRASP_CLEARANCE_M,
    HAND_QUAT,
    QUANTITY_NAMES,
    TCP,
    CostTerms,
    FailureRecord,
    Q,
    RolloutTimes,
    UprootEnv,
    grasp_opening_m,
    grip_command_N,
    grip_height,
    grip_point,
    initial_plan,
    picking_cost,
    planning_scene,
    resolve_workers,
    start_grip_N,
)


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
        out[TCP] = tcp_of(hand)
        root, axis, tilt = m.axis_state()
        out[CAP] = root + self._grip_height * axis
        out[Q["grip_N"]] = float(self.sim.grip_forces(self.target_id).sum())
        if m.attached:
            w = m.root_wrench()
            axial, bending, torsion, vm = root_stress(w.axial_N, w.bending_Nm, w.torque_Nm, m.spec.stem_diameter)
            out[Q["von_mises_Pa"]], out[Q["attached"]] = float(vm), 1.0
            out[Q["axial_Pa"]], out[Q["bending_Pa"]], out[Q["torsion_Pa"]] = float(axial), float(bending), \
                float(torsion)
        out[Q["tilt_deg"]] = tilt
        out[Q["apex_z"]] = float((root + m.apex_height_m * axis)[2])
        out[HAND_QUAT] = hand.orientation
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

    # -- what the planner reads (the same names in every engine)
    engine = "pybullet"

    @property
    def yield_stress_Pa(self) -> float:
        return float(self.mushroom.material.yield_stress_Pa)

    @property
    def cap_friction(self) -> float:
        return float(self.mushroom.material.cap_lateral_friction)

    @property
    def attached(self) -> bool:
        return bool(self.mushroom.attached)

    @property
    def failure(self) -> FailureRecord | None:
        return self.sim.failures[self.index]

    @property
    def time_s(self) -> float:
        return float(self.sim.time_s)

    @property
    def bed_apex_z(self) -> float:
        return float(self.mushroom.spec.apex[2])

    def close(self) -> None:
        self.sim.close()


# ----------------------------------------------------------------------------- workers

class WorkerError(RuntimeError):
    """A rollout worker died or stopped answering."""


def _worker_main(conn: Connection, scene: Scene, target_id: int, cfg: Config) -> None:
    """A rollout worker: its own engine copy of the master, kept in step by replaying the
    master's executed actions from the same start (the engine is deterministic, and an
    in-memory restore is exact), then rolling out its share of the samples.

    Ctrl-C in a terminal reaches the whole process group: the worker ignores it and the master,
    which handles it, shuts the pool down; a master that is gone (a closed pipe) ends the worker
    quietly, without a traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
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
    except (EOFError, KeyboardInterrupt, OSError):   # OSError: BrokenPipe, ConnectionReset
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



