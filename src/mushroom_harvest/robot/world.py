"""The "real world" (README, "The harvesting loop"): the Panda beside a bed of mushrooms with *true* parameters.

It is a separate, richer simulation than the planner's master: the full arm under joint position
control with the Panda's limits, the project's hand on its flange, a drop-off bin, and mushrooms
whose material values were drawn around the identified ones (``perturb_materials``) and are never
shown to the planner. Its ground truth judges each pick: did the root fail, did the mushroom reach
the bin, how hard did the fingers ever squeeze each cap (bruised above f_safe), which neighbours
were moved or torn out.

Grip forces are read as the planner reads them: the total normal force of both fingers on a cap,
once per control period (10 ms), not every physics step, so that "bruised" means a squeeze held
for a control period rather than a one-step contact spike.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..config import Config
from ..panda import PARK_Q
from ..scene import Scene
from ..sim.bullet import Pose
from ..sim.gripper import FINGERS, Gripper
from ..sim.mushroom import CAP_LINK
from ..sim.panda import HAND_LINK, PandaArm
from ..sim.world import BedSim

BIN_HALF_M = 0.07
MIN_CAP_FRICTION = 0.01   # the floor of any drawn or worst-case cap friction
BIN_WALL_M = 0.05
BIN_RGBA = (0.2, 0.45, 0.7, 1.0)


def perturb_materials(scene: Scene, cfg: Config, seed: int) -> Scene:
    """The bed with each mushroom's *true* E, S_y and cap friction drawn around the configured values:
    ``E x U(1 -+ s_E)``, ``S_y x U(1 -+ s_y)``, ``mu + U(-+ s_mu)`` (HarvestConfig spreads)."""
    from dataclasses import replace

    h, m = cfg.harvest, cfg.mushroom
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    out = []
    for spec in scene.mushrooms:
        base = spec.material_config(m)
        material = dict(spec.material)
        material["young_modulus_Pa"] = float(base.young_modulus_Pa * rng.uniform(1 - h.stiffness_spread,
                                                                                  1 + h.stiffness_spread))
        material["yield_stress_Pa"] = float(base.yield_stress_Pa * rng.uniform(1 - h.yield_spread, 1 + h.yield_spread))
        material["cap_lateral_friction"] = float(max(MIN_CAP_FRICTION, base.cap_lateral_friction
                                                     + rng.uniform(-h.friction_spread, h.friction_spread)))
        out.append(replace(spec, material=material))
    return replace(scene, mushrooms=tuple(out))


@dataclass
class ExecutionLog:
    """What the real world did during some executed segments."""

    sim_s: float = 0.0
    peak_grip_N: dict[int, float] = field(default_factory=dict)   # per mushroom id, fingers on its cap
    detached: list[int] = field(default_factory=list)             # ids whose root failed
    detach_time_s: dict[int, float] = field(default_factory=dict)  # and when (simulation clock)
    max_tracking_error_rad: float = 0.0
    grip_trace: list[tuple[float, float]] = field(default_factory=list)  # (t, grip on the watched cap)


class RealWorld:
    """The cell: bed (true parameters), Panda with hand, bin; steps and judges."""

    def __init__(self, scene: Scene, cfg: Config) -> None:
        self.cfg, self.scene = cfg, scene
        h = cfg.harvest
        self.sim = BedSim(scene, cfg)
        self.world = self.sim.world
        self.base = Pose.of((h.arm_base_x_m, h.arm_base_y_m, h.arm_base_z_m + scene.bed.casing_height))
        self.arm = PandaArm(self.world, self.base)
        self.gripper = Gripper(self.world, cfg.gripper, Pose.of((0, 0, 0)), mount=(self.arm.body, HAND_LINK))
        for link in (5, 6, 7):   # the hand touches the wrist only through its mount
            for hand_link in (-1, *FINGERS):
                self.world.disable_collision(self.arm.body, link, self.gripper.body, hand_link)
        self.sim.gripper = self.gripper
        self.bin_centre = np.array([h.drop_x_m, h.drop_y_m, scene.bed.casing_height])
        self._build_bin()
        self.rest_apex = {m.spec.id: m.apex().copy() for m in self.sim.mushrooms}
        self.q_target = PARK_Q.copy()
        self.gripper.open()
        self.settle(0.2)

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
            log: ExecutionLog | None = None, frame: Callable[[], None] | None = None,
            watch: int | None = None) -> None:
        """Track the timed joint trajectory (t, q, qd), interpolated every physics step; ``grip_N``
        (per sample, total squeeze) is commanded when it changes. Records into ``log``."""
        dt = self.sim.world.dt_s
        per_control = self.sim.steps_per_control
        steps = round(float(t[-1] - t[0]) / dt)
        start = self.sim.time_s
        for k in range(1, steps + 1):
            tk = t[0] + k * dt
            i = int(np.clip(np.searchsorted(t, tk) - 1, 0, len(t) - 2))
            s = float(np.clip((tk - t[i]) / max(t[i + 1] - t[i], 1e-12), 0.0, 1.0))
            self.q_target = q[i] + s * (q[i + 1] - q[i])
            self.arm.command(self.q_target, qd[i] + s * (qd[i + 1] - qd[i]))
            if grip_N is not None:
                g = float(grip_N[i])
                if abs(g - self.gripper.grip_force_N) > 1e-9 or self.gripper.finger_target_m != 0.0:
                    self.gripper.close(g)
            _, freed = self.sim.step_physics()
            if log is None:
                continue
            log.detached.extend(freed)
            for i in freed:
                log.detach_time_s[i] = self.sim.time_s
            if k % per_control == 0:
                self._record(log, watch)
            if frame is not None:
                frame()
        if log is not None:
            log.sim_s += self.sim.time_s - start

    def _record(self, log: ExecutionLog, watch: int | None) -> None:
        for m in self.sim.mushrooms:
            f = float(self.gripper.finger_forces(m.body, CAP_LINK).sum())
            if f > log.peak_grip_N.get(m.spec.id, 0.0):
                log.peak_grip_N[m.spec.id] = f
            if watch is not None and m.spec.id == watch:
                log.grip_trace.append((self.sim.time_s, f))
        err = float(np.abs(self.arm.q() - self.q_target).max())
        log.max_tracking_error_rad = max(log.max_tracking_error_rad, err)

    # -- ground truth
    def attached(self, mushroom_id: int) -> bool:
        return self.sim.mushroom(mushroom_id).attached

    def in_bin(self, mushroom_id: int) -> bool:
        p = self.sim.mushroom(mushroom_id).apex()
        d = np.abs(p[:2] - self.bin_centre[:2])
        return bool((d < BIN_HALF_M).all() and p[2] < self.bin_centre[2] + BIN_WALL_M + 0.05)

    def apex_shift_mm(self, mushroom_id: int) -> float:
        return float(np.linalg.norm(self.sim.mushroom(mushroom_id).apex() - self.rest_apex[mushroom_id]) * 1e3)

    def close(self) -> None:
        self.sim.close()

    def __enter__(self) -> RealWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
