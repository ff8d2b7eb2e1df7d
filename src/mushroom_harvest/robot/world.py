"""The "real world" (README, "The harvesting loop"): the Panda beside a bed of mushrooms with *true* parameters.

It is a separate, richer simulation than the planner's master: the full arm under joint position
control with the Panda's limits, the project's hand on its flange, a drop-off bin, and mushrooms
whose material values were drawn around the identified ones (``perturb_materials``, by the
*world's* spreads ``harvest.world_*``, which may be wider than the spreads the planner assumes)
and are never shown to the planner.

Two kinds of access, kept apart:

- **Sensing** (``sense``, ``Sensed``): what a Panda with a Franka Hand and fingertip force sensors
  gives a robot program: joint positions, velocities and torques, the external force at the
  flange, the finger width and each fingertip's normal force. The loop decides from these alone
  (and from the camera) whether a root held.
- **Ground truth** (``attached``, ``in_bin``, ``apex_shift_mm``, ``truth_of``, ``failure``,
  ``take_record``): only inside ``judging()``; outside it they raise ``TruthLockedError``. The judge
  opens it after each pick to score the run; nothing that plans or decides does.

The judge's force record is taken every physics step: the total normal force of both fingers on
each cap, its peak (a bruise is a peak above f_safe) and the time spent above f_safe.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import Config
from ..panda import ARM_JOINTS, LIMITS, PARK_Q
from ..scene import Scene
from ..sim.bullet import Pose
from ..sim.gripper import FINGERS, Gripper
from ..sim.mushroom import CAP_LINK
from ..sim.panda import HAND_LINK, PandaArm
from ..sim.world import BedSim
from .executor import ExecutionLog, Sensed

BIN_HALF_M = 0.07
MIN_CAP_FRICTION = 0.01   # the floor of any drawn or worst-case cap friction
BIN_WALL_M = 0.05
BIN_ABOVE_WALL_M = 0.05   # a mushroom at rest this far above the bin's walls still counts as in it
FALLING_M_S = 0.05        # a released cap sinking faster than this is falling (``RealWorld.in_bin``)
BIN_RGBA = (0.2, 0.45, 0.7, 1.0)
GRAVITY_M_S2 = 9.81
# the fingertip sensors' difference that steers a compliant close, low-passed with this time constant
# (s): a finger pushing a rooted cap touches it only every few physics steps (the cap springs off and
# back), and a sensor this slow (16 Hz bandwidth) reads the mean push instead of the flicker
SENSOR_FILTER_S = 0.01
BEARING_N = 0.1               # both fingertip sensors (low-passed) above this: the fingers hold the cap
CENTRING_ACCEL_M_S2 = 3.0     # the compliant close's sideways hand motion: acceleration and jerk limits,
CENTRING_JERK_M_S3 = 2000.0   # far inside the Panda's Cartesian 13 m/s^2 and 6500 m/s^3
CENTRING_MAX_M = 0.005        # and how far it may go: perception misses a cap's centre by 1-3 mm
CENTRING_STOP_S = 0.05        # the hand is brought to rest this long before the close ends, whatever it feels
MATERIAL_KEYS = ("young_modulus_Pa", "yield_stress_Pa", "cap_lateral_friction")


def _sample_at(t: np.ndarray, tk: float) -> tuple[int, float]:
    """The sample interval ``i`` of the times ``t`` that holds ``tk`` and the fraction ``s`` of it."""
    i = int(np.clip(np.searchsorted(t, tk) - 1, 0, len(t) - 2))
    return i, float(np.clip((tk - t[i]) / max(t[i + 1] - t[i], 1e-12), 0.0, 1.0))


class TruthLockedError(RuntimeError):
    """Ground truth was read outside the judge (``RealWorld.judging``)."""


def perturb_materials(scene: Scene, cfg: Config, seed: int) -> Scene:
    """The bed with each mushroom's *true* E, S_y and cap friction drawn around the configured values
    by the world's spreads: ``E x U(1 -+ s_E)``, ``S_y x U(1 -+ s_y)``, ``mu + U(-+ s_mu)``
    (``harvest.world_stiffness_spread``, ``world_yield_spread``, ``world_friction_spread``).

    A value the bed file gives for a mushroom is that mushroom's truth and is kept as it is (a bed
    can so hold a root outside any spread); the draws are made for every mushroom and value all the
    same, so that giving one value does not change the others'."""
    from dataclasses import replace

    h, m = cfg.harvest, cfg.mushroom
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    out = []
    for spec in scene.mushrooms:
        base = spec.material_config(m)
        drawn = {
            "young_modulus_Pa": float(base.young_modulus_Pa * rng.uniform(1 - h.world_stiffness_spread,
                                                                          1 + h.world_stiffness_spread)),
            "yield_stress_Pa": float(base.yield_stress_Pa * rng.uniform(1 - h.world_yield_spread,
                                                                        1 + h.world_yield_spread)),
            "cap_lateral_friction": float(max(MIN_CAP_FRICTION, base.cap_lateral_friction
                                              + rng.uniform(-h.world_friction_spread, h.world_friction_spread))),
        }
        material = dict(spec.material)
        for key in MATERIAL_KEYS:
            material.setdefault(key, drawn[key])
        out.append(replace(spec, material=material))
    return replace(scene, mushrooms=tuple(out))


@dataclass
class TruthRecord:
    """The judge's record since the last ``take_record``: per mushroom id, the peak total normal
    force of both fingers on its cap over every physics step, the time it spent above f_safe, and
    which roots failed when."""

    peak_grip_N: dict[int, float] = field(default_factory=dict)
    peak_time_s: dict[int, float] = field(default_factory=dict)     # when (simulation clock)
    over_f_safe_s: dict[int, float] = field(default_factory=dict)
    detached: list[int] = field(default_factory=list)
    detach_time_s: dict[int, float] = field(default_factory=dict)


class RealWorld:
    """The cell: bed (true parameters), Panda with hand, bin; steps, senses and (to the judge) tells
    the truth. The loop's executor (``robot.executor.Executor``) in simulation."""

    def __init__(self, scene: Scene, cfg: Config) -> None:
        self.cfg, self.scene = cfg, scene
        h = cfg.harvest
        self.sim = BedSim(scene, cfg)
        self.world = self.sim.world
        self.base = Pose.of((h.arm_base_x_m, h.arm_base_y_m, h.arm_base_z_m + scene.bed.casing_height))
        self.arm = PandaArm(self.world, self.base)
        self.gripper = Gripper(self.world, cfg.gripper, Pose.of((0, 0, 0)), mount=(self.arm.body, HAND_LINK),
                               close_speed_m_s=h.grasp_speed_m_s)
        for link in (5, 6, 7):   # the hand touches the wrist only through its mount
            for hand_link in (-1, *FINGERS):
                self.world.disable_collision(self.arm.body, link, self.gripper.body, hand_link)
        self.sim.gripper = self.gripper
        self.bin_centre = np.array([h.drop_x_m, h.drop_y_m, scene.bed.casing_height])
        self._build_bin()
        self._judging = 0
        self._record = TruthRecord()
        self._cap_of = {m.body.uid: m.spec.id for m in self.sim.mushrooms}
        self._hand_weight_N = GRAVITY_M_S2 * (cfg.gripper.hand_mass_kg + 2 * cfg.gripper.finger_mass_kg)
        self.rest_apex = {m.spec.id: m.apex().copy() for m in self.sim.mushrooms}
        self.q_target = PARK_Q.copy()
        self.as_run: list[Any] = []   # the segments of the last ``execute``, as commanded
        self.trace: Any = None        # a ``contacts.ContactTrace`` the judge set: a row every physics step
        self.gripper.open()
        self.settle(0.2)
        self._record = TruthRecord()

    def _build_bin(self) -> None:
        w, c = self.world, self.bin_centre
        parts = [((BIN_HALF_M, BIN_HALF_M, 0.005), (0.0, 0.0, 0.005))]
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            half = (0.005, BIN_HALF_M, BIN_WALL_M / 2) if sx else (BIN_HALF_M, 0.005, BIN_WALL_M / 2)
            parts.append((half, (sx * BIN_HALF_M, sy * BIN_HALF_M, BIN_WALL_M / 2)))
        self.bin = w.static_boxes([p[0] for p in parts], [p[1] for p in parts], BIN_RGBA, c.tolist())

    # -- stepping
    def settle(self, seconds: float, log: ExecutionLog | None = None,
               frame: Callable[[], None] | None = None) -> None:
        """Hold the current commands for ``seconds``."""
        self.run(np.array([0.0, seconds]), np.stack([self.q_target] * 2), np.zeros((2, 7)), None, log, frame)

    def run(self, t: np.ndarray, q: np.ndarray, qd: np.ndarray, grip_N: np.ndarray | None,
            log: ExecutionLog | None = None, frame: Callable[[], None] | None = None) -> None:
        """Track the timed joint trajectory (t, q, qd), interpolated every physics step; ``grip_N``
        (per sample, total squeeze) is commanded when it changes. The robot's readings go into
        ``log`` (once per control period), the judge's force record is kept every physics step."""
        dt = self.sim.world.dt_s
        steps = round(float(t[-1] - t[0]) / dt)
        start = self.sim.time_s
        for k in range(1, steps + 1):
            i, s = _sample_at(t, t[0] + k * dt)
            self._step(q[i] + s * (q[i + 1] - q[i]), qd[i] + s * (qd[i + 1] - qd[i]),
                       None if grip_N is None else float(grip_N[i]), k, log, frame)
        if log is not None:
            log.sim_s += self.sim.time_s - start

    def _step(self, q: np.ndarray, qd: np.ndarray, grip_N: float | None, k: int, log: ExecutionLog | None,
              frame: Callable[[], None] | None) -> np.ndarray:
        """One physics step under the joint command (q, qd) and the squeeze ``grip_N`` (None: as it
        is); ``k``: the step's number in its segment (the log reads every control period). Returns
        the fingertip sensors' readings after the step."""
        dt = self.sim.world.dt_s
        self.q_target = q
        self.arm.command(q, qd)
        if grip_N is not None and (abs(grip_N - self.gripper.grip_force_N) > 1e-9
                                   or self.gripper.finger_target_m != 0.0):
            self.gripper.close(grip_N)
        _, freed = self.sim.step_physics()
        fingers = self._record_forces(dt)
        if self.trace is not None:
            self.trace.record(self)
        self._record.detached.extend(freed)
        for i in freed:
            self._record.detach_time_s[i] = self.sim.time_s
        if log is not None and k % self.sim.steps_per_control == 0:
            log.grip_trace.append((self.sim.time_s, float(fingers.sum())))
            err = float(np.abs(self.arm.q() - self.q_target).max())
            log.max_tracking_error_rad = max(log.max_tracking_error_rad, err)
        if frame is not None:
            frame()
        return fingers

    def close_centred(self, seg: Any, log: ExecutionLog | None = None,
                      frame: Callable[[], None] | None = None) -> Any:
        """Run a close segment (its grasp held for its whole duration, its hold included) with the hand
        compliant across its closing axis until both fingers bear on the cap: the hand's sideways
        velocity follows ``harvest.grasp_centring_m_per_N_s`` times the two fingertip sensors'
        difference (low-passed, ``SENSOR_FILTER_S``), towards the finger that bears more, at most
        twice ``harvest.grasp_speed_m_s``, within ``CENTRING_ACCEL_M_S2`` and ``CENTRING_JERK_M_S3``
        and half the Panda's joint limits (Ruckig's velocity interface), and ``CENTRING_MAX_M`` from
        the grasp. A cap the perceived
        centre missed is so met by the nearer finger, which then stands while the hand brings the
        other one to it, instead of pushing the cap aside with the whole squeeze (a rooted cap gives
        way at about 0.07 N/mm). Once both fingers bear more than ``BEARING_N`` (or ``CENTRING_STOP_S``
        before the close ends) the hand comes to rest and stays: held, the cap and the hand would
        otherwise chatter against each other. Returns the close as commanded: 1 kHz samples, at
        rest at both ends, the sideways shift in ``notes["centred_mm"]`` (+: towards the left finger)."""
        from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig

        from ..motion.trajectory import Segment

        h = self.cfg.harvest
        dt = self.sim.world.dt_s
        n = round(seg.duration_s / dt)
        q0 = np.asarray(seg.q[-1], dtype=float)
        # the fingers close along the hand's y axis; the LEFT finger's pad lies on its + side
        axis = Rotation.from_quat(self.gripper.pose().orientation).as_matrix()[:, 1]
        per_m = self.arm.translation_step(q0, axis)
        # the sideways limits, and half the Panda's joint limits through this configuration's lever
        rad_per_m = np.maximum(np.abs(per_m), 1e-9)
        v_max = min(2.0 * h.grasp_speed_m_s, 0.5 * float((LIMITS.velocity / rad_per_m).min()))
        a_max = min(CENTRING_ACCEL_M_S2, 0.5 * float((LIMITS.acceleration / rad_per_m).min()))
        j_max = min(CENTRING_JERK_M_S3, 0.5 * float((LIMITS.jerk / rad_per_m).min()))
        otg, inp, out = Ruckig(1, dt), InputParameter(1), OutputParameter(1)
        inp.control_interface = ControlInterface.Velocity
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v_max], [a_max], [j_max]
        inp.current_position = inp.current_velocity = inp.current_acceleration = [0.0]
        inp.target_acceleration = [0.0]
        grip = float(seg.grip_N[-1])
        t = np.arange(n + 1) * dt
        x = np.zeros((n + 1, 3))                  # the sideways shift: position, velocity, acceleration
        bearing, held = np.zeros(2), False
        start = self.sim.time_s
        for k in range(1, n + 1):
            i, s = _sample_at(t, t[0] + k * dt)   # commanded as ``run`` commands these samples
            q_k, qd_k = q0 + x[i:i + 2, 0, None] * per_m, x[i:i + 2, 1, None] * per_m
            fingers = self._step(q_k[0] + s * (q_k[1] - q_k[0]), qd_k[0] + s * (qd_k[1] - qd_k[0]), grip, k,
                                 log, frame)
            if k == n:
                break
            bearing += min(1.0, dt / SENSOR_FILTER_S) * (fingers - bearing)
            held = held or bool(bearing.min() > BEARING_N)
            want = 0.0 if held or (n - k) * dt < CENTRING_STOP_S else \
                float(np.clip(h.grasp_centring_m_per_N_s * (bearing[0] - bearing[1]), -v_max, v_max))
            if abs(inp.current_position[0]) >= CENTRING_MAX_M and want * inp.current_position[0] > 0.0:
                want = 0.0
            inp.target_velocity = [want]
            if otg.update(inp, out) not in (Result.Working, Result.Finished):
                raise RuntimeError("Ruckig could not step the compliant close")
            x[k + 1] = (out.new_position[0], out.new_velocity[0], out.new_acceleration[0])
            out.pass_to_input(inp)
        if log is not None:
            log.sim_s += self.sim.time_s - start
        return Segment(seg.name, t, q0 + x[:, :1] * per_m, x[:, 1:2] * per_m, grip_N=np.full(n + 1, grip),
                       open_to_m=seg.open_to_m, qdd=x[:, 2:3] * per_m,
                       notes={**seg.notes, "centred_mm": float(x[-1, 0]) * 1e3})

    @property
    def time_s(self) -> float:
        return self.sim.time_s

    @property
    def commanded_q(self) -> np.ndarray:
        return np.asarray(self.q_target, dtype=float).copy()

    def execute(self, segments: Sequence[Any], log: ExecutionLog, frame: Callable[[], None] | None = None,
                sensed: dict[str, Any] | None = None) -> list[tuple[str, float]]:
        """Run a pick's segments (``robot.executor.Executor``; the same calls for a pick and for its
        replay); the robot's readings after the lift and just before the drop go into ``sensed``.
        A segment marked ``centre`` (a pick's close) runs compliant (``close_centred``) where
        ``harvest.grasp_centring_m_per_N_s`` > 0, and the segments after it follow the hand's
        sideways shift. ``as_run`` keeps the segments as they were commanded, for a replay to run
        as they are. Returns the segments' start times."""
        sensed = {} if sensed is None else sensed
        marks: list[tuple[str, float]] = []
        self.as_run = []
        offset = np.zeros(7)
        for seg in segments:
            if seg.name == "drop":
                sensed["before_drop"] = self.sense().to_dict()
            marks.append((seg.name, self.sim.time_s))
            if seg.open_to_m is not None:
                self.gripper.open(seg.open_to_m)
            if seg.centre and self.cfg.harvest.grasp_centring_m_per_N_s > 0:
                ran = self.close_centred(replace(seg, q=seg.q + offset), log, frame)
                offset = offset + ran.q[-1] - ran.q[0]
            else:
                ran = replace(seg, q=seg.q + offset, centre=False) if offset.any() else seg
                self.run(ran.t, ran.q, ran.qd, ran.grip_N, log, frame)
                if seg.hold_s > 0:
                    self.settle(seg.hold_s, log, frame)
            self.as_run.append(ran)
            if seg.name == "lift":
                sensed["after_lift"] = self.sense().to_dict()
        return marks

    def _pad_contacts(self) -> tuple[np.ndarray, dict[int, float]]:
        """One pass over the hand's contacts: the two fingertip sensors' normal forces (anything
        touching a pad) and, per mushroom id, both pads' total normal force on its cap."""
        fingers = np.zeros(2)
        caps: dict[int, float] = {}
        for c in self.world.p.getContactPoints(bodyA=self.gripper.body.uid):
            if c[3] not in FINGERS:
                continue
            fingers[FINGERS.index(c[3])] += c[9]
            mid = self._cap_of.get(c[2])
            if mid is not None and c[4] == CAP_LINK:
                caps[mid] = caps.get(mid, 0.0) + c[9]
        return fingers, caps

    def _record_forces(self, dt_s: float) -> np.ndarray:
        """The judge's per-cap totals of this step (peak, time above f_safe); returns the fingertip
        sensors' readings."""
        fingers, caps = self._pad_contacts()
        rec, f_safe = self._record, self.cfg.gripper.f_safe_N
        for mid, f in caps.items():
            if f > rec.peak_grip_N.get(mid, 0.0):
                rec.peak_grip_N[mid] = f
                rec.peak_time_s[mid] = self.sim.time_s
            if f > f_safe:
                rec.over_f_safe_s[mid] = rec.over_f_safe_s.get(mid, 0.0) + dt_s
        return fingers

    # -- sensing: what the robot itself has
    def sense(self) -> Sensed:
        """The robot's sensors now: joints (q, qd, measured torque), the external force at the
        flange, finger width and the fingertip sensors' normal forces."""
        states = self.world.p.getJointStates(self.arm.body.uid, list(ARM_JOINTS))
        fingers, _ = self._pad_contacts()
        # the mount's reaction is the force the flange exerts on the hand (at rest: the hand's weight,
        # upwards); less that, it is what the hand carries or is held back by (a hand at rest: zero)
        mount = self.gripper.flange.reaction()[:3]
        external = -mount - np.array([0.0, 0.0, -self._hand_weight_N])
        return Sensed(self.sim.time_s, np.array([s[0] for s in states]), np.array([s[1] for s in states]),
                      np.array([s[3] for s in states]), external, self.gripper.opening_m(), fingers)

    # -- ground truth: the judge's only
    @contextmanager
    def judging(self) -> Iterator[RealWorld]:
        """Open the ground truth for the judge (nested uses are fine)."""
        self._judging += 1
        try:
            yield self
        finally:
            self._judging -= 1

    def _truth(self, what: str) -> None:
        if not self._judging:
            raise TruthLockedError(f"{what} is ground truth: only the judge reads it (inside RealWorld.judging())")

    def attached(self, mushroom_id: int) -> bool:
        self._truth("whether a root holds")
        return self.sim.mushroom(mushroom_id).attached

    def in_bin(self, mushroom_id: int) -> bool:
        """Whether the mushroom is in the bin: its apex inside the walls and below their top (plus
        BIN_ABOVE_WALL_M), or released over the bin and still falling into it. The judge looks
        right after a pick's drop, and a cap the hand lets go 0.2 m above the bin is still in the
        air then (it lands about 0.1 s after the drop's ``harvest.drop_wait_s`` of 0.3 s): falling
        with its whole cap inside the walls, nothing but the bin is under it."""
        self._truth("whether a mushroom is in the bin")
        m = self.sim.mushroom(mushroom_id)
        p = m.apex()
        d = np.abs(p[:2] - self.bin_centre[:2])
        if not (d < BIN_HALF_M).all():
            return False
        if p[2] < self.bin_centre[2] + BIN_WALL_M + BIN_ABOVE_WALL_M:
            return True
        if m.attached or (d + m.spec.cap_diameter / 2.0 >= BIN_HALF_M).any():
            return False
        bullet = self.world.p
        falling = bullet.getLinkState(m.body.uid, CAP_LINK, computeLinkVelocity=1)[6][2] < -FALLING_M_S
        return bool(falling and not bullet.getContactPoints(bodyA=m.body.uid, bodyB=self.gripper.body.uid))

    def apex_shift_mm(self, mushroom_id: int) -> float:
        self._truth("how far a mushroom moved")
        return float(np.linalg.norm(self.sim.mushroom(mushroom_id).apex() - self.rest_apex[mushroom_id]) * 1e3)

    def apexes(self) -> dict[int, np.ndarray]:
        self._truth("where the mushrooms are")
        return {m.spec.id: m.apex().copy() for m in self.sim.mushrooms}

    def failure(self, mushroom_id: int) -> Any:
        """The root failure record of a mushroom (``FailureRecord`` or None)."""
        self._truth("when a root failed")
        return self.sim.failures[self.sim.mushrooms.index(self.sim.mushroom(mushroom_id))]

    def take_record(self) -> TruthRecord:
        """The judge's force and failure record since the last call (and a fresh one started)."""
        self._truth("the force on each cap")
        out, self._record = self._record, TruthRecord()
        return out

    def truth_of(self, apex: np.ndarray, match_m: float) -> int | None:
        """The true mushroom nearest ``apex`` within ``match_m``: a standing one, or one lying loose in
        the bed (its root failed on an earlier pick but it fell from the hand), which the camera
        sees and a later pick may put in the bin; never one already in the bin."""
        self._truth("which mushroom stands where")
        best, best_d = None, match_m
        for m in self.sim.mushrooms:
            if not m.attached and self.in_bin(m.spec.id):
                continue
            d = float(np.linalg.norm(m.apex() - np.asarray(apex)))
            if d < best_d:
                best, best_d = m.spec.id, d
        return best

    def close(self) -> None:
        self.sim.close()

    def __enter__(self) -> RealWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
