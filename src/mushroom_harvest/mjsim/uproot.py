"""The uprooting task in MuJoCo: a master and batched rollouts with no Python per physics step.

``MjUprootSim`` is the MuJoCo engine of the task (``mushroom_harvest.task``): the same actions,
quantities and master interface as PyBullet's ``planning.uproot.UprootSim``, built from the same
``Scene`` and ``Config`` (``model.py``).

Rollouts (``rollouts``): every sample's whole maneuver runs in one call of ``mujoco.rollout`` (C,
threads), controls precomputed per physics step in NumPy: the flange target of every physics step
(the twist integrated under the speed and acceleration bounds per control step, the target then
moved along a straight line and a slerp across the period, as PyBullet's ``step_control`` does),
the fingers' squeeze, the root springs' gates and the equality switches.

The root must still fail at the physics step where its stress crosses S_y (eq. 3). MuJoCo's
rollout has no callback, so the scheme is:

1. roll every sample out with the roots as they are (attached ones stay attached);
2. from the recorded joint positions, compute each attached root's Von Mises stress at every
   physics step (vectorised over samples, steps and mushrooms) and find each sample's first step
   where one crosses S_y;
3. resume those samples from the state recorded at that step with the failed roots released
   (their springs' gates and their holds' ``eq_active`` set to 0 from the next step on), and
   overwrite the rest of their trajectory;
4. repeat 2-3 on the resumed samples until no further root fails.

Up to the crossing, a sample's trajectory *is* the step-by-step one (same model, same controls);
at the crossing, PyBullet's loop detaches the root after that physics step, which is exactly
where the resume starts. MuJoCo's solver warm start is disabled in the model, so a step depends
on the recorded state alone and the resumed trajectory is bit-equal to one stepped in Python with
the check after every physics step (``tests/test_engines.py`` holds it to such a reference).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout
from scipy.spatial.transform import Rotation

from ..config import Config, ConfigError
from ..hand import TCP_OFFSET_M, top_down, z_axis
from ..mushroom.model import RootSection
from ..scene import Scene
from ..task import (
    CAP,
    HAND_QUAT,
    QUANTITY_NAMES,
    TCP,
    FailureRecord,
    Q,
    grasp_opening_m,
    grip_command_N,
    grip_height,
    grip_point,
    start_grip_N,
)
from .model import UprootModel, build_uproot_model, hold_timeconst_s, rollout_dt_s

STATE_SPEC = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
CONTROL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_EQ_ACTIVE
                   | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT)
_QPOS = 1  # the state vector starts with the time, then qpos
_EZ = np.array([0.0, 0.0, 1.0])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions [x, y, z, w], batched over leading axes."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Quaternions [x, y, z, w] of rotation vectors (..., 3) (sin(a/2)/a by its series near 0)."""
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    small = angle < 1e-6
    scale = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([v * scale, np.cos(half)], axis=-1)


@dataclass
class MjState:
    """A saved master: MuJoCo's physics state plus the commands and flags the task keeps."""

    physics: np.ndarray
    twist: np.ndarray
    target_pos: np.ndarray
    target_quat: np.ndarray
    grip_N: float
    attached: np.ndarray
    failures: tuple[FailureRecord | None, ...]


@dataclass
class Trajectory:
    """A batch of simulated maneuvers, one row per physics step (after the step)."""

    states: np.ndarray       # (K, N, nstate)
    touch: np.ndarray        # (K, N, 2) normal force on each finger pad (N)
    von_mises: np.ndarray    # (K, N, n) each root's stress, 0 where it had failed before the step
    fail_step: np.ndarray    # (K, n) physics step at which each root failed, -1 if it did not


class MjUprootSim:
    """One MuJoCo master of the uprooting task and its batched rollouts.

    ``threads`` > 1 spreads the rollouts over that many threads of ``mujoco.rollout`` (the
    counterpart of PyBullet's worker processes, with no state to keep in step: each batch starts
    from the master's state itself)."""

    engine = "mujoco"

    def __init__(self, scene: Scene, target_id: int, cfg: Config, threads: int = 1, park_hand: bool = False) -> None:
        """``park_hand``: the hand 1 m above its grasp (a bed left alone, as PyBullet's ``BedSim``
        without a gripper)."""
        self.cfg, self.scene, self.target_id = cfg, scene, target_id
        ids = [m.id for m in scene.mushrooms]
        if target_id not in ids:
            raise KeyError(f"no mushroom with id {target_id}")
        self.index = ids.index(target_id)
        spec = scene.mushrooms[self.index]
        self.spec = spec
        if grasp_opening_m(spec) > cfg.gripper.max_opening_m:
            raise ConfigError(f"mushroom {target_id}: cap_diameter = {spec.cap_diameter} m does not fit the "
                              f"gripper's {cfg.gripper.max_opening_m} m opening with 1 cm to spare")
        yaw = float(Rotation.from_quat(spec.orientation).as_euler("xyz")[2])
        grasp = top_down(grip_point(spec) + np.array([0.0, 0.0, 1.0 if park_hand else 0.0]), yaw)
        hand = (grasp.position, grasp.orientation)
        opening = grasp_opening_m(spec)
        roll_dt, tc = rollout_dt_s(cfg), hold_timeconst_s(cfg)
        self.master_model = build_uproot_model(scene, cfg, hand, opening, cfg.sim.physics_dt_s, tc)
        self.rollout_model = (self.master_model if roll_dt == cfg.sim.physics_dt_s
                              else build_uproot_model(scene, cfg, hand, opening, roll_dt, tc))
        self.threads = max(1, int(threads))
        self._pool = mj_rollout.Rollout(nthread=self.threads if self.threads > 1 else 0)
        self._roll_datas = [mujoco.MjData(self.rollout_model.model) for _ in range(self.threads)]
        self._master_data = [mujoco.MjData(self.master_model.model)]
        self._master_pool = mj_rollout.Rollout(nthread=0)  # the master steps one sample, on this thread
        data = self.master_model.initial_data()
        self.physics = np.empty(mujoco.mj_stateSize(self.master_model.model, STATE_SPEC))
        mujoco.mj_getState(self.master_model.model, data, self.physics, STATE_SPEC)
        self._init_arrays(self.master_model)
        self.twist = np.zeros(6)
        self.target_pos = np.asarray(grasp.position, dtype=float)
        self.target_quat = np.asarray(grasp.orientation, dtype=float)
        self.grip_N = 0.0
        n = len(scene.mushrooms)
        self.attached_all = np.ones(n, dtype=bool)
        self.failures: list[FailureRecord | None] = [None] * n
        self._grip_height = grip_height(spec)
        self.goal = grip_point(spec) + np.array([0.0, 0.0, cfg.cost.goal_offset_m])
        self.start_grip_N = start_grip_N(spec, cfg)
        dt = cfg.sim.control_dt_s
        m = cfg.mppi
        self._dv = np.array([m.max_linear_accel_m_s2] * 3 + [m.max_angular_accel_rad_s2] * 3) * dt
        self._vmax = np.array([m.max_linear_speed_m_s] * 3 + [m.max_angular_speed_rad_s] * 3)
        self.last_rollout_split: dict[str, float] | None = None
        self._last_quantities: np.ndarray | None = None

    def _init_arrays(self, um: UprootModel) -> None:
        ms = um.mushrooms
        self._chain = np.array([[m.chain_qpos + j for j in range(4)] for m in ms]) + _QPOS   # (n, 4)
        self._base = np.array([[m.base_qpos + j for j in range(6)] for m in ms]) + _QPOS     # (n, 6)
        self._kp = np.array([m.kp for m in ms])
        self._rest = np.array([m.rest for m in ms])
        secs = [RootSection(m.spec.stem_diameter) for m in ms]
        self._area = np.array([s.area_m2 for s in secs])
        self._c_over_i = np.array([s.fibre_m / s.second_moment_m4 for s in secs])
        self._c_over_j = np.array([s.fibre_m / s.polar_moment_m4 for s in secs])
        self._yield = np.array([m.spec.material_config(self.cfg.mushroom).yield_stress_Pa for m in ms])
        self._hand = um.hand_qpos + _QPOS
        self._nu, self._neq = um.model.nu, um.model.neq
        base_rot = Rotation.from_quat([m.spec.orientation for m in ms])
        self._base_R = base_rot.as_matrix()                       # (n, 3, 3)
        self._base_pos = np.array([m.spec.position for m in ms], dtype=float)

    # -- what the planner reads (the same names in every engine)
    @property
    def yield_stress_Pa(self) -> float:
        return float(self._yield[self.index])

    @property
    def cap_friction(self) -> float:
        return float(self.spec.material_config(self.cfg.mushroom).cap_lateral_friction)

    @property
    def attached(self) -> bool:
        return bool(self.attached_all[self.index])

    @property
    def failure(self) -> FailureRecord | None:
        return self.failures[self.index]

    @property
    def time_s(self) -> float:
        return float(self.physics[0])

    @property
    def bed_apex_z(self) -> float:
        return float(self.spec.apex[2])

    def _stem_frame(self, i: int, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Root point, stem axis (world) and stem axis in the bed frame of mushroom ``i`` from its
        six chain coordinates ``b`` (..., 6): slides x y z, then Rx(a) Ry(b) Rz(c) (MuJoCo's order)."""
        ca, sa, cb, sb = np.cos(b[..., 3]), np.sin(b[..., 3]), np.cos(b[..., 4]), np.sin(b[..., 4])
        axis_local = np.stack([sb, -sa * cb, ca * cb], axis=-1)
        R = self._base_R[i]
        return self._base_pos[i] + b[..., 0:3] @ R.T, axis_local @ R.T, axis_local

    def _stress_parts(self, i: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Axial, bending and torsion share (sqrt(3) tau) of eq. 2 for root ``i`` at joints ``q`` (..., 4)."""
        spring = self._kp[i] * (q - self._rest[i])
        return (spring[..., 0] / self._area[i], np.hypot(spring[..., 1], spring[..., 2]) * self._c_over_i[i],
                np.sqrt(3.0) * np.abs(spring[..., 3]) * self._c_over_j[i])

    # -- controls
    def _flange_path(self, actions: np.ndarray, n_sub: int) -> tuple[np.ndarray, ...]:
        """Flange targets of every physics step (K, T n_sub, 3) and (K, T n_sub, 4 wxyz), the grip
        command per control step (K, T), and the twist, target position and quaternion after the
        last step (for the master)."""
        k, horizon, _ = actions.shape
        dt = self.cfg.sim.control_dt_s
        twists = np.empty((k, horizon, 6))
        twist = np.broadcast_to(self.twist, (k, 6))
        for t in range(horizon):  # the acceleration bound makes the twist a recursion in time
            twist = twist + np.clip(np.clip(actions[:, t, :6], -self._vmax, self._vmax) - twist, -self._dv, self._dv)
            twists[:, t] = twist
        steps = twists[..., 3:] * dt                                           # rotation vectors per step
        turn = _quat_from_rotvec(steps)                                        # (K, T, 4)
        quats = np.empty((k, horizon + 1, 4))
        quats[:, 0] = self.target_quat
        for t in range(horizon):
            quats[:, t + 1] = _quat_mul(turn[:, t], quats[:, t])
        z = z_axis(quats)
        # the TCP moves by v dt while the hand turns about it: the flange by v dt + TCP (z_t - z_(t+1))
        moves = twists[..., :3] * dt + TCP_OFFSET_M * (z[:, :-1] - z[:, 1:])
        poses = np.concatenate([np.broadcast_to(self.target_pos, (k, 1, 3)),
                                self.target_pos + np.cumsum(moves, axis=1)], axis=1)   # (K, T + 1, 3)
        s = np.arange(1, n_sub + 1) / n_sub
        out_pos = (poses[:, :-1, None] + s[None, None, :, None] * (poses[:, 1:] - poses[:, :-1])[:, :, None])
        # slerp from q_t to q_(t+1) = exp(step) q_t: exp(s step) q_t, a rotation about a fixed axis
        sub = _quat_mul(_quat_from_rotvec(steps[:, :, None, :] * s[None, None, :, None]), quats[:, :-1, None, :])
        out_pos = out_pos.reshape(k, horizon * n_sub, 3)
        out_quat = sub[..., [3, 0, 1, 2]].reshape(k, horizon * n_sub, 4)
        twist, pos, quat = twists[:, -1], poses[:, -1], quats[:, -1]
        grip = grip_command_N(actions[:, :, 6], self.cfg)
        return out_pos, out_quat, grip, twist, pos, quat

    def _controls(self, um: UprootModel, grip: np.ndarray, flange_pos: np.ndarray, flange_quat: np.ndarray,
                  n_sub: int) -> np.ndarray:
        k, nsteps = flange_pos.shape[:2]
        nu, neq = self._nu, self._neq
        ctl = np.zeros((k, nsteps, nu + neq + 7))
        per_step = np.repeat(grip, n_sub, axis=1)
        for a in um.finger_ctrl:
            ctl[..., a] = -per_step / 2.0
        for m, alive in zip(um.mushrooms, self.attached_all, strict=True):
            ctl[..., m.spring_ctrl:m.spring_ctrl + 4] = float(alive)
            ctl[..., nu + m.hold_eq:nu + m.hold_eq + 2] = float(alive)
        held = {m.hold_eq for m in um.mushrooms} | {m.hold_eq + 1 for m in um.mushrooms}
        for e in range(neq):
            if e not in held:  # the finger coupling and the hand's weld to its target
                ctl[..., nu + e] = 1.0
        ctl[..., nu + neq:nu + neq + 3] = flange_pos
        ctl[..., nu + neq + 3:] = flange_quat
        return ctl

    # -- the batched simulation with the failure scheme
    def _von_mises(self, states: np.ndarray) -> np.ndarray:
        """Eq. 2 on the elastic wrench of every root, (..., n), from states (..., nstate)."""
        q = states[..., self._chain]                           # (..., n, 4)
        spring = self._kp * (q - self._rest)
        axial = spring[..., 0] / self._area
        bend = np.hypot(spring[..., 1], spring[..., 2]) * self._c_over_i
        tau = np.abs(spring[..., 3]) * self._c_over_j
        sigma_x = np.maximum(axial + bend, 0.0)
        return np.sqrt(sigma_x * sigma_x + 3.0 * tau * tau)

    def simulate(self, um: UprootModel, datas: list[mujoco.MjData], start: np.ndarray,
                 control: np.ndarray) -> tuple[Trajectory, dict[str, float]]:
        """Roll ``control`` (K, N, ncontrol) out from ``start`` with the failure scheme (module
        docstring); the controls of released roots are switched off in place. ``datas``: one
        MjData per thread (the rollout pool's threads, or one for the master)."""
        pool = self._pool if datas is self._roll_datas else self._master_pool
        t0 = time.perf_counter()
        k, nsteps = control.shape[:2]
        states, sens = pool.rollout(um.model, datas, start[None], control, control_spec=CONTROL_SPEC)
        t_step = time.perf_counter() - t0
        n = len(um.mushrooms)
        t1 = time.perf_counter()
        vm = self._von_mises(states)                                            # (K, N, n)
        alive = np.broadcast_to(self.attached_all, (k, n)).copy()
        fail_step = np.full((k, n), -1)
        begin = np.zeros(k, dtype=int)
        todo = np.arange(k) if self.attached_all.any() else np.arange(0)     # nothing left to fail
        steps = np.arange(nsteps)
        nu = self._nu
        while todo.size:
            later = steps[None, :, None] >= begin[todo][:, None, None]           # not scanned yet
            cross = (vm[todo] > self._yield) & alive[todo][:, None, :] & later
            any_step = cross.any(axis=2)
            has = any_step.any(axis=1)
            if not has.any():
                break
            rows = todo[has]
            s = np.argmax(any_step[has], axis=1)
            which = cross[has, s]                                               # (m, n)
            fail_step[rows] = np.where(which, s[:, None], fail_step[rows])
            alive[rows] &= ~which
            ctl = control[rows]
            after = steps[None, :] > s[:, None]
            for i, m in enumerate(um.mushrooms):
                off = after & ~alive[rows, i][:, None]
                ctl[..., m.spring_ctrl:m.spring_ctrl + 4] *= ~off[..., None]
                ctl[..., nu + m.hold_eq:nu + m.hold_eq + 2] *= ~off[..., None]
            control[rows] = ctl
            rem = nsteps - 1 - s
            keep = rem > 0
            rows, s, rem, ctl = rows[keep], s[keep], rem[keep], ctl[keep]
            if rows.size == 0:
                break
            length = int(rem.max())
            idx = s[:, None] + 1 + np.arange(length)[None, :]
            valid = idx < nsteps
            sub_ctl = ctl[np.arange(len(rows))[:, None], np.minimum(idx, nsteps - 1)]
            new_states, new_sens = pool.rollout(um.model, datas, states[rows, s], sub_ctl, control_spec=CONTROL_SPEC)
            r = np.broadcast_to(rows[:, None], idx.shape)[valid]
            states[r, idx[valid]] = new_states[valid]
            sens[r, idx[valid]] = new_sens[valid]
            vm[rows] = self._von_mises(states[rows])
            begin[rows] = s + 1
            todo = rows
        before = (fail_step[:, None, :] < 0) | (steps[None, :, None] <= fail_step[:, None, :])
        vm_all = np.where(before & self.attached_all[None, None, :], vm, 0.0)
        t_fail = time.perf_counter() - t1
        touch = sens[..., list(um.touch_sensor)]
        return Trajectory(states, touch, vm_all, fail_step), {"stepping_s": t_step, "failure_s": t_fail}

    def _quantities(self, traj: Trajectory, grip: np.ndarray, n_sub: int) -> np.ndarray:
        """Quantities (K, T, Q) at the end of every control period."""
        k, nsteps = traj.states.shape[:2]
        horizon = nsteps // n_sub
        ends = n_sub * (np.arange(horizon) + 1) - 1
        st = traj.states[:, ends]                                              # (K, T, nstate)
        out = np.zeros((k, horizon, len(QUANTITY_NAMES)))
        hand_pos = st[..., self._hand:self._hand + 3]
        hand_wxyz = st[..., self._hand + 3:self._hand + 7]
        hand_xyzw = hand_wxyz[..., [1, 2, 3, 0]]
        out[..., TCP] = hand_pos + TCP_OFFSET_M * z_axis(hand_xyzw)
        i = self.index
        origin, axis, axis_local = self._stem_frame(i, st[..., self._base[i]])
        out[..., CAP] = origin + self._grip_height * axis
        # the squeeze's peak over the period's physics steps (a bruise is a peak at any step)
        out[..., Q["grip_N"]] = traj.touch.sum(axis=-1)[:, :horizon * n_sub].reshape(k, horizon, n_sub).max(axis=-1)
        fs = traj.fail_step[:, i]
        attached = ((fs[:, None] < 0) | (fs[:, None] > ends[None, :])) & self.attached_all[i]
        axial, bend, tors = self._stress_parts(i, st[..., self._chain[i]])
        out[..., Q["von_mises_Pa"]] = np.where(attached, traj.von_mises[:, ends, i], 0.0)
        out[..., Q["attached"]] = attached
        out[..., Q["axial_Pa"]] = np.where(attached, axial, 0.0)
        out[..., Q["bending_Pa"]] = np.where(attached, bend, 0.0)
        out[..., Q["torsion_Pa"]] = np.where(attached, tors, 0.0)
        out[..., Q["tilt_deg"]] = np.degrees(np.arccos(np.clip(axis_local[..., 2], -1.0, 1.0)))
        out[..., Q["apex_z"]] = (origin + self.spec.stem_height * axis + self.spec.cap_height * axis)[..., 2]
        out[..., HAND_QUAT] = hand_xyzw
        others = np.arange(traj.von_mises.shape[2]) != i
        if others.any():
            peak = traj.von_mises[..., others].reshape(k, horizon, n_sub, -1).max(axis=(2, 3))
            out[..., Q["neighbour_vm_Pa"]] = peak
            ofs = traj.fail_step[:, others]                                    # (K, n-1)
            gone = (ofs[:, None, :] >= 0) & (ofs[:, None, :] <= ends[None, :, None])
            gone |= ~self.attached_all[others][None, None, :]
            out[..., Q["neighbours_detached"]] = gone.sum(axis=-1)
        out[..., Q["grip_cmd_N"]] = grip
        return out

    def _run(self, um: UprootModel, datas: list[mujoco.MjData], actions: np.ndarray
             ) -> tuple[np.ndarray, Trajectory, tuple[np.ndarray, ...]]:
        n_sub = round(self.cfg.sim.control_dt_s / um.model.opt.timestep)
        t0 = time.perf_counter()
        fpos, fquat, grip, *after = self._flange_path(np.asarray(actions, dtype=float), n_sub)
        control = self._controls(um, grip, fpos, fquat, n_sub)
        t_sync = time.perf_counter() - t0
        traj, split = self.simulate(um, datas, self.physics, control)
        t0 = time.perf_counter()
        q = self._quantities(traj, grip, n_sub)
        split["sync_s"] = t_sync + time.perf_counter() - t0
        self.last_rollout_split = split
        return q, traj, tuple(after)

    # -- the RolloutEnv side
    def rollouts(self, actions: np.ndarray) -> np.ndarray:
        """Quantities (K, T, Q) of each action sequence (K, T, 7) from the master's state, stepped
        at ``mujoco.rollout_physics_dt_s`` in ``threads`` threads; the master is left as it was."""
        q, _, _ = self._run(self.rollout_model, self._roll_datas, actions)
        return q

    # -- the master
    def apply(self, action: np.ndarray) -> np.ndarray:
        """One control step of the master under ``action`` (7,); returns its quantities."""
        um = self.master_model
        q, traj, (twist, pos, quat) = self._run(um, self._master_data, np.asarray(action, dtype=float)[None, None])
        self._advance(traj, um)
        self.twist, self.target_pos, self.target_quat = twist[0], pos[0], quat[0]
        self.grip_N = float(q[0, -1, Q["grip_cmd_N"]])
        self._last_quantities = q[0, -1].copy()
        return q[0, -1]

    # -- closed loop: the master re-synchronised from the robot's sensing
    def next_flange(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where ``action`` would take the master's flange target in one control period: position
        and orientation [x, y, z, w] (what the real arm is commanded to)."""
        *_, pos, quat = self._flange_path(np.asarray(action, dtype=float)[None, None], 1)
        return pos[0].copy(), quat[0].copy()

    def follow(self, flange_pos: np.ndarray, flange_quat: np.ndarray, twist: np.ndarray, grip_N: float) -> np.ndarray:
        """One control period of the master with its hand moved along the *real* hand's path: the
        flange target goes in a straight line (and a slerp) to the sensed pose, the grip as commanded,
        and the hand's velocity is the sensed one. The cap and the roots follow by the master's own
        physics. Returns the quantities."""
        um = self.master_model
        n_sub = round(self.cfg.sim.control_dt_s / um.model.opt.timestep)
        s = np.arange(1, n_sub + 1) / n_sub
        q0, q1 = np.asarray(self.target_quat, dtype=float), np.asarray(flange_quat, dtype=float)
        if float(q0 @ q1) < 0.0:
            q1 = -q1
        rel = Rotation.from_quat(q1) * Rotation.from_quat(q0).inv()
        quats = (Rotation.from_rotvec(s[:, None] * rel.as_rotvec()[None]) * Rotation.from_quat(q0)).as_quat()
        fpos = (self.target_pos + s[:, None] * (np.asarray(flange_pos) - self.target_pos))[None]
        grip = np.array([[float(grip_N)]])
        control = self._controls(um, grip, fpos, quats[None][..., [3, 0, 1, 2]], n_sub)
        traj, _ = self.simulate(um, self._master_data, self.physics, control)
        q = self._quantities(traj, grip, n_sub)
        self._advance(traj, um)
        self.twist = np.asarray(twist, dtype=float).copy()
        self.target_pos, self.target_quat = np.asarray(flange_pos, dtype=float).copy(), q1.copy()
        self.grip_N = float(grip_N)
        self._last_quantities = q[0, -1].copy()
        return q[0, -1]

    def set_yield_stress(self, yield_stress_Pa: float) -> None:
        """The target root's S_y in the master and its rollouts (an online estimate)."""
        self._yield[self.index] = float(yield_stress_Pa)

    def _advance(self, traj: Trajectory, um: UprootModel) -> None:
        """Make the last recorded state the master's, and record the roots that failed."""
        for i in np.flatnonzero(traj.fail_step[0] >= 0):
            s = int(traj.fail_step[0, i])
            st = traj.states[0, s]
            axial, bend, tors = (float(v) for v in self._stress_parts(i, st[self._chain[i]]))
            origin, axis, axis_local = self._stem_frame(i, st[self._base[i]])
            spec = um.mushrooms[i].spec
            apex = origin + (spec.stem_height + spec.cap_height) * axis
            self.failures[i] = FailureRecord(float(st[0]), axial, bend, tors, float(traj.von_mises[0, s, i]),
                                             float(np.degrees(np.arccos(np.clip(axis_local[2], -1, 1)))),
                                             float(apex[2] - spec.apex[2]))
            self.attached_all[i] = False
        self.physics = traj.states[0, -1].copy()

    def hold(self, seconds: float) -> None:
        """Step the master with the hand where it is and the grip as commanded (a settle)."""
        um = self.master_model
        n = round(seconds / um.model.opt.timestep)
        if n < 1:
            return
        self._last_quantities = None
        fpos = np.broadcast_to(self.target_pos, (1, n, 3))
        fquat = np.broadcast_to(self.target_quat[[3, 0, 1, 2]], (1, n, 4))
        control = self._controls(um, np.full((1, n), self.grip_N), fpos, fquat, 1)
        traj, _ = self.simulate(um, self._master_data, self.physics, control)
        self._advance(traj, um)

    def close_on_cap(self, grip_N: float | None = None, settle_s: float = 0.3) -> None:
        """The master's start: the fingers closed on the target cap at ``start_grip_N``, settled."""
        self.grip_N = float(self.start_grip_N if grip_N is None else grip_N)
        self.hold(settle_s)

    def quantities(self) -> np.ndarray:
        """The master's quantities now: those of the last control step, or (after a settle or a
        restore) the state's own, read with the commands in force; a neighbour's stress is then
        its stress now, not a period's peak."""
        if self._last_quantities is not None:
            return self._last_quantities.copy()
        um = self.master_model
        n = len(self.scene.mushrooms)
        traj = Trajectory(self.physics[None, None], np.zeros((1, 1, 2)),
                          np.where(self.attached_all, self._von_mises(self.physics), 0.0)[None, None],
                          np.full((1, n), -1))
        data = self._master_data[0]
        row = self._controls(um, np.array([[self.grip_N]]), self.target_pos[None, None],
                             self.target_quat[[3, 0, 1, 2]][None, None], 1)[0, 0]
        mujoco.mj_setState(um.model, data, self.physics, STATE_SPEC)
        mujoco.mj_setState(um.model, data, row, CONTROL_SPEC)
        mujoco.mj_forward(um.model, data)
        traj.touch[0, 0] = data.sensordata[list(um.touch_sensor)]
        return self._quantities(traj, np.array([[self.grip_N]]), 1)[0, 0]

    def apexes(self) -> np.ndarray:
        """Every mushroom's cap apex now, (n, 3), world frame."""
        out = []
        for i, m in enumerate(self.scene.mushrooms):
            origin, axis, _ = self._stem_frame(i, self.physics[self._base[i]])
            out.append(origin + (m.stem_height + m.cap_height) * axis)
        return np.array(out)

    def save(self) -> MjState:
        return MjState(self.physics.copy(), self.twist.copy(), self.target_pos.copy(), self.target_quat.copy(),
                       self.grip_N, self.attached_all.copy(), tuple(self.failures))

    def restore(self, state: MjState) -> None:
        self.physics = state.physics.copy()
        self.twist, self.target_pos, self.target_quat = state.twist.copy(), state.target_pos.copy(), \
            state.target_quat.copy()
        self.grip_N = state.grip_N
        self.attached_all = state.attached.copy()
        self.failures = list(state.failures)
        self._last_quantities = None

    def discard(self, state: MjState) -> None:
        """Nothing to free: a MuJoCo state is a plain array."""

    def close(self) -> None:
        self._pool.close()
        self._master_pool.close()
