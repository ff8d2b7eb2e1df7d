"""A simulated grasp trial (VGN's ``execute_grasp``, with the foundation's gripper and bed).

One trial, from a saved start state of the bed with the gripper parked out of the way:

1. *Approach*: the open hand (``opening_m``) is checked for interpenetration with the bed at
   ``APPROACH_STEPS`` poses from ``PREGRASP_M`` back along the approach to the grasp pose (static
   closest-point queries, no physics: VGN moves in and aborts on contact). Any overlap with the
   casing or a mushroom is ``collision``.
2. *Close* with exactly f_safe (``GripperConfig.f_safe_N``) in total until the fingers stop. A
   grasp that needs more than f_safe to hold the cap will slip in the next steps: there is no
   second, harder squeeze. Outcomes: ``empty`` (closed on nothing: both fingers not on one cap),
   ``knocked`` (a root failed while closing: an off-centre finger pushed a cap over).
3. *Lift*: the held cap's root is released (breaking it is the uprooting planner's job, not the
   grasp's) and the hand rises ``LIFT_M`` at ``LIFT_SPEED_M_S`` and holds for ``HOLD_S``.
   ``slipped`` when the cap did not come up with the hand or a finger lost it, ``over_force``
   when the measured squeeze ever exceeded f_safe by more than ``FORCE_TOLERANCE``.
   Otherwise ``success``.

The width reported is the opening after closing (VGN's label).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..scene import Scene
from ..sim.bullet import Pose
from ..sim.world import BedSim
from .grasp import Grasp

PREGRASP_M = 0.05         # approach start, back along the approach axis (VGN: 5 cm)
APPROACH_STEPS = 6        # poses checked from the pregrasp to the grasp
PARK = Pose.of((0.0, 0.0, 1.5), (1.0, 0.0, 0.0, 0.0))
PENETRATION_M = 5e-4      # deeper overlap than this counts as a collision (m)
CONTACT_N = 0.05          # a finger holds a cap when its normal force is above this (N)
LIFT_M = 0.05
LIFT_SPEED_M_S = 0.1
HOLD_S = 0.2
FORCE_TOLERANCE = 0.10    # relative head-room on the measured squeeze over f_safe (solver noise)

OUTCOMES = ("success", "collision", "empty", "knocked", "slipped", "over_force")


@dataclass(frozen=True)
class TrialOutcome:
    """What one simulated grasp did."""

    outcome: str             # one of OUTCOMES
    width_m: float           # opening after closing (0 when it never closed)
    mushroom_id: int | None  # the cap the fingers held, if any
    peak_force_N: float      # largest total squeeze measured on the held cap

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    @property
    def code(self) -> int:
        return OUTCOMES.index(self.outcome)

    def to_dict(self) -> dict[str, object]:
        return {"outcome": self.outcome, "width_m": round(self.width_m, 6), "mushroom_id": self.mushroom_id,
                "peak_force_N": round(self.peak_force_N, 4)}


class GraspTrialSim:
    """A bed in PyBullet with a parked gripper; ``run`` executes one grasp from the same start
    state every time (in-memory save/restore)."""

    def __init__(self, scene: Scene, cfg: Config | None = None) -> None:
        self.cfg = cfg or Config()
        self.sim = BedSim(scene, self.cfg)
        self.gripper = self.sim.add_gripper(PARK)
        self.start = self.sim.save()

    def close(self) -> None:
        self.sim.close()

    def __enter__(self) -> GraspTrialSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- phases
    def _collides(self) -> bool:
        world, body = self.sim.world, self.gripper.body
        others = [self.sim.casing] + [m.body for m in self.sim.mushrooms]
        for other in others:
            for c in world.closest_points(body, other, 0.0):
                if c[8] < -PENETRATION_M:
                    return True
        return False

    def _place(self, flange: Pose, opening_m: float) -> None:
        g = self.gripper
        g.body.set_pose(flange)
        for j in (0, 1):
            g.body.reset_joint(j, opening_m / 2.0)
        g.open(opening_m)
        g.move_to(flange)

    def _held(self) -> tuple[int | None, float]:
        """Index of the mushroom both fingers press on (largest squeeze) and that squeeze (N)."""
        best, best_f = None, 0.0
        for i, m in enumerate(self.sim.mushrooms):
            f = self.gripper.finger_forces(m.body)
            if f.min() > CONTACT_N and f.sum() > best_f:
                best, best_f = i, float(f.sum())
        return best, best_f

    def run(self, grasp: Grasp) -> TrialOutcome:
        """Execute ``grasp`` (its width is the opening before closing) from the start state."""
        cfg = self.cfg
        self.sim.restore(self.start)
        opening = float(np.clip(grasp.width, 0.0, cfg.gripper.max_opening_m))
        flange = grasp.flange()
        approach = grasp.approach
        for s in np.linspace(PREGRASP_M, 0.0, APPROACH_STEPS):
            self._place(Pose(flange.position - s * approach, flange.orientation), opening)
            if self._collides():
                return TrialOutcome("collision", 0.0, None, 0.0)
        f_safe = cfg.gripper.f_safe_N
        g = self.gripper
        g.close(f_safe)
        dt = cfg.sim.control_dt_s
        max_steps = int(np.ceil((opening / 2.0 / cfg.gripper.finger_speed_m_s + 0.15) / dt))
        last = g.opening_m()
        still = 0
        for _ in range(max_steps):
            self.sim.step_control()
            now = g.opening_m()
            still = still + 1 if abs(now - last) < 5e-5 else 0
            last = now
            if still >= 5:
                break
        width = g.opening_m()
        if any(f is not None for f in self.sim.failures):
            return TrialOutcome("knocked", width, None, 0.0)
        index, force = self._held()
        if index is None:
            return TrialOutcome("empty", width, None, 0.0)
        m = self.sim.mushrooms[index]
        mid = m.spec.id
        m.detach()
        apex0 = m.apex()
        peak = force
        n_lift = round(LIFT_M / LIFT_SPEED_M_S / dt)
        for k in range(n_lift + round(HOLD_S / dt)):
            rise = LIFT_M * min(k + 1, n_lift) / n_lift
            self.sim.step_control(Pose(flange.position + np.array([0.0, 0.0, rise]), flange.orientation))
            peak = max(peak, float(g.finger_forces(m.body).sum()))
        f = g.finger_forces(m.body)
        if m.apex()[2] - apex0[2] < 0.8 * LIFT_M or f.min() <= CONTACT_N:
            return TrialOutcome("slipped", width, mid, peak)
        if peak > f_safe * (1.0 + FORCE_TOLERANCE):
            return TrialOutcome("over_force", width, mid, peak)
        return TrialOutcome("success", width, mid, peak)
