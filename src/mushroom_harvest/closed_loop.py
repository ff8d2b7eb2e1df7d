"""Closed-loop MPPI during the uproot (the paper's future work), with the master kept in step with
what the robot senses.

Open loop, the planner runs MPPI in its master to the end and the arm replays the master's hand
path. Closed loop, every control period (``sim.control_dt_s``, 10 ms):

1. MPPI updates its plan from the master's state (K rollouts of T steps, as open loop);
2. the real arm is sent to where the plan's first action takes the master's hand (IK from the
   joints the robot reads, one control period of joint motion) with the action's grip (at least
   ``harvest.carry_grip_N`` once the real hand has risen ``motion.pick.freed_rise_m`` above its
   grasp: the root has failed, and the fingers carry the cap, as in the open loop); the loop
   hands over to the straight lift ``harvest.after_failure_s`` after the master's root failed,
   at the first period from which that lift touches nothing (``motion.pick.lift_segment``);
3. the master is re-synchronised from the robot's sensing: its hand is moved along the real hand's
   path (the pose from the joint readings through the arm's forward kinematics, the velocity from
   two readings) with the grip as commanded, and the master's cap and roots follow by the master's
   own physics, a model-based estimate of the cap's state; the fingertip sensors and the finger
   width check that the real hand still holds the cap (it stops if not).

Adapted online, the root's strength: a root whose master counterpart failed while the real hand
still feels the cap pull it down by more than ``ROOTED_PULL_N`` beyond its weight for
``PULL_PERIODS`` control periods (a freed cap weighs ~0.2 N; a root that holds pulls several newtons
within a few millimetres of stretch) has survived a stress the master thought fatal: the master goes
back to its state before that failure, is driven along the real hand's path since then with the
root holding (as the real one did), and takes for the target's S_y ``YIELD_GAIN`` times the highest
stress the root met on that path (the real root survived it); MPPI plans on from there
(``restores`` in the record).

The pull is the sensed flange force with the hand's own inertia taken out (its mass times the
acceleration of two joint readings) and the cap's estimated weight.

Not adapted: the root's stiffness. Estimating E from the flange force against the displacement
needs forces that the external-force estimate of a Panda (or the hand mount's reaction here, which
also carries the hand's own inertia, ~0.8 kg times an acceleration known only from differentiated
joint readings) does not resolve: a bending failure loads the cap laterally by ~0.1 N. The master's
stiffness stays the identified one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from .config import Config, ConfigError
from .hand import TCP_OFFSET_M, z_axis
from .panda import LIMITS
from .scene import Scene
from .task import CAP, Q, UprootEnv, grip_command_N, initial_plan, planning_scene

ROOTED_PULL_N = 1.0   # a cap pulling the hand down by more than its weight plus this is still rooted
PULL_PERIODS = 3      # ... for this many control periods in a row (not one jolt)
YIELD_GAIN = 1.2      # a root that survived a stress is taken to be at least this much stronger
MAX_RESTORES = 3
MAX_TCP_ERROR_MM = 10.0   # the loop stops when the real hand is this far from where it sent it
GRAVITY_M_S2 = 9.81


@dataclass
class ClosedLoopRecord:
    """What the closed loop did, per control period and in all."""

    t_s: list[float] = field(default_factory=list)
    pull_N: list[float] = field(default_factory=list)          # sensed downward pull beyond the cap's weight
    master_attached: list[bool] = field(default_factory=list)
    tcp_error_mm: list[float] = field(default_factory=list)    # real TCP vs where the arm was commanded
    restores: list[dict[str, float]] = field(default_factory=list)
    slowed: int = 0                                            # periods the joint speed limits cut short
    stop: str = ""
    updates: int = 0
    wall_s: float = 0.0
    q_end: np.ndarray | None = None
    tcp_end: np.ndarray | None = None
    quat_end: np.ndarray | None = None
    grip_end_N: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {"updates": self.updates, "stop": self.stop, "wall_s": round(self.wall_s, 3),
                "restores": self.restores, "slowed_periods": self.slowed,
                "max_tcp_error_mm": round(max(self.tcp_error_mm, default=0.0), 2),
                "master_detach_s": next((t for t, a in zip(self.t_s, self.master_attached, strict=True) if not a),
                                        None)}


def closed_loop_uproot(world: Any, model: Any, master_scene: Scene, target_id: int, plan_cfg: Config, cfg: Config,
                       seed: int, workers: int, log: Any, frame: Any, holds: Any, executed: list[Any],
                       warm_start: np.ndarray | None = None) -> ClosedLoopRecord:
    """Uproot ``target_id`` closed loop (module docstring), from the real hand closed on its cap.

    ``model``: the arm model (IK, FK) of the perceived cell; ``master_scene``: the Real2Sim scene;
    ``plan_cfg``: the master's configuration (``pipeline.planning_config``); ``log``: the real
    world's execution log; ``holds``: the loop's test of a sensor reading for a held cap;
    ``executed``: each control period's joint motion is appended to it as a ``Segment`` (what a
    resume replays); ``warm_start``: MPPI's first mean plan (the open-loop plan's first actions)."""
    from .motion.pick import freed_grip_N, freed_rise_m, lift_segment
    from .planning.mppi import MPPI, MppiSettings
    from .planning.planner import after_detach, make_master
    from .sim.arm import UnreachableError

    if plan_cfg.mppi.engine != "mujoco":
        raise ConfigError("harvest.uproot_control = closed-loop re-synchronises the master every control period: "
                          f"it needs mppi.engine = mujoco (not {plan_cfg.mppi.engine})")
    wall0 = time.perf_counter()
    sub = planning_scene(master_scene, target_id)
    master = make_master("mujoco", sub, target_id, plan_cfg, workers)
    rec = ClosedLoopRecord()
    try:
        master.close_on_cap()
        env = UprootEnv(master, None)
        first = initial_plan(plan_cfg, master.start_grip_N)
        if warm_start is not None and len(warm_start):
            first[:min(len(first), len(warm_start))] = warm_start[:len(first)]
        mppi = MPPI(MppiSettings.from_config(plan_cfg.mppi), seed=seed, initial_plan=first)
        dt = cfg.sim.control_dt_s
        spec = sub.by_id(target_id)
        weight_N = GRAVITY_M_S2 * spec.mass_properties(plan_cfg.mushroom).mass_kg
        hand_kg = cfg.gripper.hand_mass_kg + 2 * cfg.gripper.finger_mass_kg
        velocity = np.zeros(3)
        q_cmd = np.asarray(world.q_target, dtype=float).copy()
        follower = JointFollower(q_cmd, dt)
        # a compliant close (robot.world.RealWorld.close_centred) moved the real hand onto the cap's
        # centre, which the master has where perception put it: its hand follows the real one less that
        close = next((seg for seg in reversed(executed) if seg.name == "close"), None)
        centring = np.zeros(3) if close is None else \
            np.asarray(model.fk(close.q[-1]).position) - np.asarray(model.fk(close.q[0]).position)
        prev = model.fk(world.sense().q_rad)
        prev_tcp = prev.position + TCP_OFFSET_M * z_axis(prev.orientation)
        grasp_z, risen, freed_rise = float(prev_tcp[2]), 0.0, freed_rise_m(plan_cfg)
        others = [s for s in master_scene.mushrooms if s.id != target_id]

        def lift_is_clear(q: np.ndarray) -> bool:
            """Whether the straight lift from ``q`` touches nothing: the hand may end a bend beside
            a neighbour, and once the loop has ended the carry must start from where it stopped."""
            pose = model.fk(q)
            try:
                lift_segment(model, q, pose.position + TCP_OFFSET_M * z_axis(pose.orientation),
                             np.asarray(pose.orientation, dtype=float), spec, cfg, others)
            except UnreachableError:
                return False
            return True

        start = model.fk(q_cmd)
        cmd_pos, cmd_quat = np.asarray(start.position, dtype=float), np.asarray(start.orientation, dtype=float)
        t0 = world.sim.time_s
        narrowed, before_fail, since_fail, pulled = False, master.save(), [], 0
        grip = master.start_grip_N
        for _ in range(round(plan_cfg.mppi.time_limit_s / dt)):
            if master.attached:
                master.discard(before_fail)
                before_fail = master.save()
            result = mppi.update(env)
            rec.updates += 1
            action = result.action
            # the plan's step from the master's hand (where the robot sensed its hand) is added to the
            # arm's last command: the command path stays smooth while the master tracks the real hand
            pos, quat = master.next_flange(action)
            cmd_pos = cmd_pos + (pos - master.target_pos)
            cmd_quat = (Rotation.from_quat(quat) * Rotation.from_quat(master.target_quat).inv()
                        * Rotation.from_quat(cmd_quat)).as_quat()
            tcp = cmd_pos + TCP_OFFSET_M * z_axis(cmd_quat)
            try:
                q_next = model.ik(tcp, cmd_quat, q_cmd)
            except UnreachableError as exc:
                rec.stop = f"the arm cannot follow the plan: {exc}"
                break
            # the arm goes there as fast as its joint velocity, acceleration and jerk limits allow,
            # sampled at 1 kHz (the open loop stretches the plan in time for the same reason); the
            # master then follows the real hand
            grip = float(grip_command_N(action[6], plan_cfg))
            # a hand this high above its grasp holds a freed cap: the carry grip at least (open loop too)
            grip = float(freed_grip_N(np.array([grip]), np.array([risen]), freed_rise, cfg)[0])
            seg, reached = follower.toward(q_next, grip)
            rec.slowed += not reached
            q_next = seg.q[-1]
            world.run(seg.t, seg.q, seg.qd, seg.grip_N, log, frame)
            executed.append(seg)
            q_cmd = q_next
            sensed = world.sense()
            hand = model.fk(sensed.q_rad)
            real_tcp = hand.position + TCP_OFFSET_M * z_axis(hand.orientation)
            turn = _rotvec(prev.orientation, hand.orientation)
            twist = np.concatenate([(real_tcp - prev_tcp) / dt, turn / dt])
            accel, velocity = (twist[:3] - velocity) / dt, twist[:3]
            prev, prev_tcp = hand, real_tcp
            risen = max(risen, float(real_tcp[2]) - grasp_z)
            q = master.follow(hand.position - centring, hand.orientation, twist, grip)
            if q[Q["attached"]] < 0.5 and not narrowed:
                mppi, narrowed = after_detach(mppi, plan_cfg, seed, action), True
            # the flange reading also carries the force that accelerates the hand itself: taken out
            pull = float(-(sensed.flange_force_N[2] + hand_kg * accel[2]) - weight_N)
            rec.t_s.append(world.sim.time_s - t0)
            rec.pull_N.append(pull)
            rec.master_attached.append(bool(q[Q["attached"]] > 0.5))
            sent = model.fk(q_next)    # where the (limited) command put the hand
            rec.tcp_error_mm.append(float(np.linalg.norm(real_tcp - (sent.position + TCP_OFFSET_M
                                                                     * z_axis(sent.orientation))) * 1e3))
            if rec.tcp_error_mm[-1] > MAX_TCP_ERROR_MM:
                rec.stop = f"the hand is {rec.tcp_error_mm[-1]:.0f} mm from where the plan sent it"
                break
            reading = sensed.to_dict()
            if not holds(reading):
                rec.stop = "the cap is no longer in the hand (fingertip sensors and width)"
                break
            if master.attached:
                since_fail = []
                continue
            since_fail.append((hand.position, hand.orientation, twist, grip))
            # the master's root failed; does the real one still pull the hand back?
            pulled = pulled + 1 if pull > ROOTED_PULL_N else 0
            if pulled >= PULL_PERIODS and len(rec.restores) < MAX_RESTORES:
                fail = master.failure
                survived = float(fail.von_mises_Pa) if fail is not None else master.yield_stress_Pa
                master.restore(before_fail)
                master.set_yield_stress(np.inf)
                for pos, *rest in since_fail:   # catch up with the real hand, the root holding as the real one did
                    q = master.follow(pos - centring, *rest)
                    survived = max(survived, float(q[Q["von_mises_Pa"]]))
                # the real root survived every stress of that path (as the master computes it), the
                # failure's included, which exceeded the S_y the master had
                master.set_yield_stress(YIELD_GAIN * survived)
                rec.restores.append({"t_s": round(world.sim.time_s - t0, 3), "pull_N": round(pull, 3),
                                     "yield_stress_Pa": round(master.yield_stress_Pa, 1),
                                     "still_attached": bool(master.attached)})
                mppi = MPPI(MppiSettings.from_config(plan_cfg.mppi), seed=seed + len(rec.restores),
                            initial_plan=_held_plan(mppi.plan, plan_cfg.mppi.horizon))
                narrowed, pulled, since_fail = False, 0, []
                if master.attached:
                    master.discard(before_fail)
                    before_fail = master.save()
                continue
            if pulled == 0 and len(since_fail) >= PULL_PERIODS:
                if np.linalg.norm(master.goal - q[CAP]) < plan_cfg.cost.goal_tolerance_m:
                    rec.stop = "goal reached with the cap free"
                    break
                if len(since_fail) * dt >= cfg.harvest.after_failure_s - 1e-9 and lift_is_clear(q_cmd):
                    rec.stop = "the root failed: the straight lift takes over"   # motion.pick.uproot_end_s
                    break
        else:
            rec.stop = "time limit"
        # brought to rest within the limits where the last command left it: the carry starts there
        stop = follower.stop(grip)
        world.run(stop.t, stop.q, stop.qd, stop.grip_N, log, frame)
        executed.append(stop)
        q_cmd = stop.q[-1]
        hand = model.fk(q_cmd)
        rec.q_end, rec.quat_end = q_cmd.copy(), np.asarray(hand.orientation, dtype=float)
        rec.tcp_end = hand.position + TCP_OFFSET_M * z_axis(hand.orientation)
        rec.grip_end_N = grip
        rec.wall_s = time.perf_counter() - wall0
        return rec
    finally:
        master.close()


class JointFollower:
    """The closed loop's joint command: each control period, Ruckig's online step from the arm's
    commanded state (position, velocity, acceleration) to the velocity that would cover the step to
    the IK of the plan's next pose in one period, within the Panda's velocity, acceleration and
    jerk limits; 1 kHz samples, so that the executed motion is as smooth as the open loop's
    (``motion.trajectory``)."""

    def __init__(self, q_rad: np.ndarray, control_dt_s: float) -> None:
        from ruckig import InputParameter, OutputParameter, Ruckig

        from .motion.trajectory import SAMPLE_DT_S

        self.dt, self.sample_dt = control_dt_s, SAMPLE_DT_S
        self.steps = max(1, round(control_dt_s / SAMPLE_DT_S))
        self.otg, self.inp, self.out = Ruckig(7, SAMPLE_DT_S), InputParameter(7), OutputParameter(7)
        self.inp.max_velocity, self.inp.max_acceleration = LIMITS.velocity.tolist(), LIMITS.acceleration.tolist()
        self.inp.max_jerk = LIMITS.jerk.tolist()
        self.inp.current_position = np.asarray(q_rad, dtype=float).tolist()
        self.inp.current_velocity = self.inp.current_acceleration = [0.0] * 7

    def _run(self, steps: int | None, grip_N: float, name: str = "uproot") -> Any:
        from ruckig import Result

        from .motion.trajectory import Segment

        rows = [np.concatenate([self.inp.current_position, self.inp.current_velocity,
                                self.inp.current_acceleration])]
        k = 0
        while steps is None or k < steps:
            result = self.otg.update(self.inp, self.out)
            if result not in (Result.Working, Result.Finished):
                raise RuntimeError(f"Ruckig could not step the closed loop's command ({result})")
            rows.append(np.concatenate([self.out.new_position, self.out.new_velocity, self.out.new_acceleration]))
            self.out.pass_to_input(self.inp)
            k += 1
            if steps is None and result == Result.Finished:
                break
        x = np.array(rows)
        t = np.arange(len(x)) * self.sample_dt
        return Segment(name, t, x[:, :7], x[:, 7:14], grip_N=np.full(len(t), grip_N), qdd=x[:, 14:])

    def toward(self, q_target: np.ndarray, grip_N: float) -> tuple[Any, bool]:
        """One control period towards ``q_target``; and whether the arm got there."""
        from ruckig import ControlInterface

        q0 = np.asarray(self.inp.current_position)
        want = np.clip((np.asarray(q_target) - q0) / self.dt, -LIMITS.velocity, LIMITS.velocity)
        # the velocity interface: no overshoot to catch a position; what this period falls short
        # by, the next period's velocity makes up
        self.inp.control_interface = ControlInterface.Velocity
        self.inp.target_velocity, self.inp.target_acceleration = want.tolist(), [0.0] * 7
        seg = self._run(self.steps, grip_N)
        return seg, bool(np.abs(seg.q[-1] - q_target).max() < 1e-4)

    def stop(self, grip_N: float) -> Any:
        """Brake to rest (velocity and acceleration zero) as fast as the limits allow."""
        from ruckig import ControlInterface

        self.inp.control_interface = ControlInterface.Velocity
        self.inp.target_velocity, self.inp.target_acceleration = [0.0] * 7, [0.0] * 7
        return self._run(None, grip_N)


def _held_plan(plan: np.ndarray, horizon: int) -> np.ndarray:
    """A fresh MPPI's mean plan after a restore: the current plan's grip, the hand still."""
    out = np.zeros((horizon, plan.shape[1]))
    out[:, 6] = plan[0, 6]
    return out


def _rotvec(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """The rotation vector (world frame) that turns orientation ``qa`` into ``qb`` ([x, y, z, w])."""
    return (Rotation.from_quat(qb) * Rotation.from_quat(qa).inv()).as_rotvec()
