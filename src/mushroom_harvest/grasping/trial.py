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

*Only what is near the grasp is simulated* (``local=True``, the default): the approach check
runs in the whole bed and also finds every mushroom that comes within ``NEAR_M`` of the open
hand at any approach pose or at the top of the lift; the close and the lift then run in a bed of
just those mushrooms and the ones touching them, in turn (``TOUCH_M``: a pushed cap can push its
neighbour). A mushroom outside that set cannot be reached by the hand in this trial, so leaving
it out changes no outcome it could have; it saves the physics of its five-link root chain and its
root check at every 1 ms step, most of a trial's cost on a bed of ten. Such beds are built once
per set of mushrooms and reused. ``benchmarks/grasp_trials.py`` measures the speed-up and the
agreement of the outcomes with ``local=False`` (the whole bed in every trial).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..scene import Scene
from ..sim.bullet import Pose
from ..sim.gripper import Gripper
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
NEAR_M = 0.030            # a mushroom this close to the open hand on its path takes part in the physics
TOUCH_M = 0.010           # ... and so does every mushroom whose cap is this close to one that does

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


class _Bed:
    """One simulated bed with a parked gripper and its saved start state."""

    def __init__(self, scene: Scene, cfg: Config) -> None:
        self.sim = BedSim(scene, cfg)
        self.gripper = self.sim.add_gripper(PARK)
        self.start = self.sim.save()

    def close(self) -> None:
        self.sim.close()


class GraspTrialSim:
    """A bed in PyBullet with a parked gripper; ``run`` executes one grasp from the same start
    state every time (in-memory save/restore). With ``local`` (the default) the close and lift
    run in a bed of only the mushrooms near the grasp (module docstring); ``physics_dt_s`` is
    their physics step (default ``sim.physics_dt_s``; the grasp data use 2 ms, which must divide
    the control period). A judge of a detector (``evaluate.py``) uses ``local=False``."""

    def __init__(self, scene: Scene, cfg: Config | None = None, local: bool = True,
                 physics_dt_s: float | None = None) -> None:
        self.cfg = cfg or Config()
        self.scene = scene
        self.local = local
        self.physics_dt_s = physics_dt_s or self.cfg.sim.physics_dt_s
        self.full = _Bed(scene, self.cfg)
        self._beds: dict[tuple[int, ...], _Bed] = {}
        self._touching = self._touch_graph()

    # the whole bed, as before (evaluate.py and the tests read these)
    @property
    def sim(self) -> BedSim:
        return self.full.sim

    @property
    def gripper(self) -> Gripper:
        return self.full.gripper

    def close(self) -> None:
        self.full.close()
        for bed in self._beds.values():
            bed.close()
        self._beds.clear()

    def __enter__(self) -> GraspTrialSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- which mushrooms take part
    def _touch_graph(self) -> list[set[int]]:
        """For each mushroom, the mushrooms whose caps lie within ``TOUCH_M`` of its cap."""
        ms = self.scene.mushrooms
        centre = np.array([m.apex for m in ms]).reshape(-1, 3)
        radius = np.array([m.cap_diameter / 2.0 for m in ms])
        gap = np.linalg.norm(centre[:, None, :2] - centre[None, :, :2], axis=-1) - radius[:, None] - radius[None, :]
        return [set(np.flatnonzero((gap[i] < TOUCH_M) & (np.arange(len(ms)) != i)).tolist()) for i in range(len(ms))]

    def _closure(self, near: set[int]) -> tuple[int, ...]:
        todo, seen = list(near), set(near)
        while todo:
            for j in self._touching[todo.pop()]:
                if j not in seen:
                    seen.add(j)
                    todo.append(j)
        return tuple(sorted(seen))

    def _bed_of(self, members: tuple[int, ...]) -> _Bed:
        if not self.local:
            return self.full
        bed = self._beds.get(members)
        if bed is None:
            sub = Scene(self.scene.bed, tuple(self.scene.mushrooms[i] for i in members))
            bed = self._beds[members] = _Bed(sub, self.cfg)
        return bed

    # -- phases
    @staticmethod
    def _place(bed: _Bed, flange: Pose, opening_m: float) -> None:
        g = bed.gripper
        g.body.set_pose(flange)
        for j in (0, 1):
            g.body.reset_joint(j, opening_m / 2.0)
        g.open(opening_m)
        g.move_to(flange)

    def _approach(self, flange: Pose, approach: np.ndarray, opening_m: float) -> set[int] | None:
        """The approach in the whole bed: None on a collision, else the mushrooms near the hand
        (``local`` only: the whole bed needs no such set, and no query of the lift's top)."""
        full = self.full
        world, body = full.sim.world, full.gripper.body
        near: set[int] = set()
        reach = NEAR_M if self.local else 0.0
        poses = [Pose(flange.position - s * approach, flange.orientation)
                 for s in np.linspace(PREGRASP_M, 0.0, APPROACH_STEPS)]
        if self.local:
            poses.append(Pose(flange.position + np.array([0.0, 0.0, LIFT_M]), flange.orientation))
        for k, pose in enumerate(poses):
            self._place(full, pose, opening_m)
            checking = k < APPROACH_STEPS
            if checking:
                for c in world.closest_points(body, full.sim.casing, 0.0):
                    if c[8] < -PENETRATION_M:
                        return None
            for i, m in enumerate(full.sim.mushrooms):
                points = world.closest_points(body, m.body, reach)
                if checking and any(c[8] < -PENETRATION_M for c in points):
                    return None
                if points:
                    near.add(i)
        return near

    def _held(self, bed: _Bed) -> tuple[int | None, float]:
        """Index of the mushroom both fingers press on (largest squeeze) and that squeeze (N)."""
        best, best_f = None, 0.0
        for i, m in enumerate(bed.sim.mushrooms):
            f = bed.gripper.finger_forces(m.body)
            if f.min() > CONTACT_N and f.sum() > best_f:
                best, best_f = i, float(f.sum())
        return best, best_f

    def run(self, grasp: Grasp) -> TrialOutcome:
        """Execute ``grasp`` (its width is the opening before closing) from the start state."""
        cfg = self.cfg
        self.full.sim.restore(self.full.start)
        opening = float(np.clip(grasp.width, 0.0, cfg.gripper.max_opening_m))
        flange = grasp.flange()
        near = self._approach(flange, grasp.approach, opening)
        if near is None:
            return TrialOutcome("collision", 0.0, None, 0.0)
        bed = self._bed_of(self._closure(near))
        with bed.sim.time_step(self.physics_dt_s):
            return self._close_and_lift(bed, flange, opening)

    def _close_and_lift(self, bed: _Bed, flange: Pose, opening: float) -> TrialOutcome:
        cfg = self.cfg
        sim, g = bed.sim, bed.gripper
        sim.restore(bed.start)
        self._place(bed, flange, opening)
        f_safe = cfg.gripper.f_safe_N
        g.close(f_safe)
        dt = cfg.sim.control_dt_s
        max_steps = int(np.ceil((opening / 2.0 / cfg.gripper.finger_speed_m_s + 0.15) / dt))
        last = g.opening_m()
        still = 0
        for _ in range(max_steps):
            sim.step_control()
            now = g.opening_m()
            still = still + 1 if abs(now - last) < 5e-5 else 0
            last = now
            if still >= 5:
                break
        width = g.opening_m()
        if any(f is not None for f in sim.failures):
            return TrialOutcome("knocked", width, None, 0.0)
        index, force = self._held(bed)
        if index is None:
            return TrialOutcome("empty", width, None, 0.0)
        m = sim.mushrooms[index]
        mid = m.spec.id
        m.detach()
        apex0 = m.apex()
        peak = force
        n_lift = round(LIFT_M / LIFT_SPEED_M_S / dt)
        for k in range(n_lift + round(HOLD_S / dt)):
            rise = LIFT_M * min(k + 1, n_lift) / n_lift
            sim.step_control(Pose(flange.position + np.array([0.0, 0.0, rise]), flange.orientation))
            peak = max(peak, float(g.finger_forces(m.body).sum()))
        f = g.finger_forces(m.body)
        if m.apex()[2] - apex0[2] < 0.8 * LIFT_M or f.min() <= CONTACT_N:
            return TrialOutcome("slipped", width, mid, peak)
        if peak > f_safe * (1.0 + FORCE_TOLERANCE):
            return TrialOutcome("over_force", width, mid, peak)
        return TrialOutcome("success", width, mid, peak)
