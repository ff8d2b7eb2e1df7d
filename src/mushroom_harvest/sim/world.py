"""The simulation framework: a bed of breakable mushrooms and a floating gripper in PyBullet.

``BedSim`` builds a ``Scene`` into a ``World``, steps it at the physics rate while checking each
attached mushroom's root stress (eq. 2-3) after every physics step, and saves/restores its whole
state (the engine's state plus which mushrooms are attached and what the gripper was told). Its
casing and caps wear the bed's colours (``appearance.py``: seeded, varying per bed, clump and
mushroom), which a colour camera sees; physics never reads them.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pybullet

from ..config import Config
from ..mushroom.model import root_stress
from ..scene import Scene
from ..task import FailureRecord
from .appearance import Appearance, bed_seed, draw_appearance
from .bullet import Body, Pose, World
from .gripper import Gripper
from .mushroom import CAP_LINK, STEM_LINK, SimMushroom
from .transforms import slerp

CASING_RGBA = (0.36, 0.27, 0.2, 1.0)
CASING_THICKNESS_M = 0.02


@dataclass
class SimState:
    """A saved simulation: engine state id plus the Python-side flags the engine does not keep."""

    bullet_id: int
    time_s: float
    attached: tuple[bool, ...]
    lock_q: tuple[np.ndarray, ...]
    failures: tuple[FailureRecord | None, ...] = ()
    gripper: tuple[Pose, float, float] | None = None


@dataclass
class StepLog:
    """What happened during one ``step_control``: the peak Von Mises stress of each mushroom
    and the ids of mushrooms that came free."""

    von_mises_Pa: np.ndarray
    detached: list[int] = field(default_factory=list)


class BedSim:
    """A mushroom bed (and optionally a gripper) in one PyBullet client."""

    def __init__(self, scene: Scene, cfg: Config | None = None, gui: bool = False,
                 appearance_seed: int | None = None) -> None:
        self.cfg = cfg or Config()
        self.scene = scene
        self.world = World(self.cfg.sim, gui=gui)
        self.casing = self._build_casing()
        self.mushrooms: list[SimMushroom] = [
            SimMushroom(self.world, spec, spec.material_config(self.cfg.mushroom), self.cfg.sim, scene.bed)
            for spec in scene.mushrooms]
        self.appearance = draw_appearance(scene, bed_seed(scene) if appearance_seed is None else appearance_seed)
        self._paint(self.appearance)
        self.failures: list[FailureRecord | None] = [None] * len(self.mushrooms)
        self.gripper: Gripper | None = None
        self._steps_per_control = max(1, round(self.cfg.sim.control_dt_s / self.cfg.sim.physics_dt_s))

    def _build_casing(self) -> Body:
        """The casing: a flat bed's a box whose top is ``casing_height``; a rough bed's the height
        field of ``bed.surface.grid()`` (the samples MuJoCo's model reads too)."""
        w, bed = self.world, self.scene.bed
        if not bed.casing.is_flat:
            body = w.heightfield(bed.surface.grid(), CASING_RGBA)
            body.dynamics(-1, lateralFriction=self.cfg.sim.casing_friction)
            return body
        half = [bed.size[0] / 2.0 + 0.05, bed.size[1] / 2.0 + 0.05, CASING_THICKNESS_M / 2.0]
        col = w.collision_shape(shapeType=pybullet.GEOM_BOX, halfExtents=half)
        vis = w.visual_shape(shapeType=pybullet.GEOM_BOX, halfExtents=half, rgbaColor=CASING_RGBA)
        body = w.multibody(baseMass=0.0, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                           basePosition=[0.0, 0.0, bed.casing_height - CASING_THICKNESS_M / 2.0])
        body.dynamics(-1, lateralFriction=self.cfg.sim.casing_friction)
        return body

    def _paint(self, look: Appearance) -> None:
        """Colour the casing (a rough one textured) and every cap and stem (``appearance.py``)."""
        p = self.world.p
        texture = look.texture_file()
        if texture is not None:
            try:
                tid = p.loadTexture(str(texture))
            finally:
                texture.unlink(missing_ok=True)
            p.changeVisualShape(self.casing.uid, -1, textureUniqueId=tid, rgbaColor=[1.0, 1.0, 1.0, 1.0])
        else:
            p.changeVisualShape(self.casing.uid, -1, rgbaColor=[*look.casing_rgb, 1.0])
        for m in self.mushrooms:
            p.changeVisualShape(m.body.uid, CAP_LINK, rgbaColor=[*look.cap_rgb[m.spec.id], 1.0])
            p.changeVisualShape(m.body.uid, STEM_LINK, rgbaColor=[*look.stem_rgb[m.spec.id], 1.0])

    # -- parts
    def add_gripper(self, pose: Pose, opening_m: float | None = None) -> Gripper:
        self.gripper = Gripper(self.world, self.cfg.gripper, pose, opening_m)
        return self.gripper

    def mushroom(self, mushroom_id: int) -> SimMushroom:
        for m in self.mushrooms:
            if m.spec.id == mushroom_id:
                return m
        raise KeyError(f"no mushroom with id {mushroom_id}")

    @property
    def detach_time_s(self) -> list[float | None]:
        """When each mushroom's root failed (s, simulation clock), None while attached."""
        return [None if f is None else f.time_s for f in self.failures]

    @property
    def time_s(self) -> float:
        return self.world.time_s

    @property
    def steps_per_control(self) -> int:
        return self._steps_per_control

    @contextlib.contextmanager
    def time_step(self, dt_s: float) -> Iterator[None]:
        """Step at ``dt_s`` inside the block (the sampling rollouts' coarser model), then go back;
        ``dt_s`` must divide the control period."""
        old, old_n = self.world.dt_s, self._steps_per_control
        n = round(self.cfg.sim.control_dt_s / dt_s)
        if n < 1 or abs(self.cfg.sim.control_dt_s / dt_s - n) > 1e-6:
            raise ValueError(f"physics step {dt_s} s does not divide the control period {self.cfg.sim.control_dt_s} s")
        self.world.set_time_step(dt_s)
        self._steps_per_control = n
        try:
            yield
        finally:
            self.world.set_time_step(old)
            self._steps_per_control = old_n

    # -- stepping
    def step_physics(self) -> tuple[np.ndarray, list[int]]:
        """One physics step, then the root check of every attached mushroom (eq. 3)."""
        self.world.step()
        stress = np.zeros(len(self.mushrooms))
        freed = []
        for i, m in enumerate(self.mushrooms):
            if not m.attached:
                continue
            vm = m.von_mises()
            stress[i] = vm
            if vm > m.material.yield_stress_Pa:
                w = m.root_wrench()
                axial, bending, torsion, vm = root_stress(w.axial_N, w.bending_Nm, w.torque_Nm, m.spec.stem_diameter)
                self.failures[i] = FailureRecord(self.world.time_s, float(axial), float(bending), float(torsion),
                                                 float(vm), m.tilt_deg(), float(m.apex()[2] - m.spec.apex[2]))
                m.detach()
                freed.append(m.spec.id)
        return stress, freed

    def step_control(self, gripper_target: Pose | None = None) -> StepLog:
        """One control period (control_dt / physics_dt physics steps). A ``gripper_target`` is
        reached at the period's end along a straight line (slerp for the orientation), moved every
        physics step: stepping the flange target once per control period would jerk the hand
        with accelerations of hundreds of m/s^2 and shake a held cap out of the grip."""
        peak = np.zeros(len(self.mushrooms))
        freed: list[int] = []
        n = self._steps_per_control
        path: tuple[list[list[float]], list[tuple[float, ...]]] | None = None
        if gripper_target is not None:
            if self.gripper is None:
                raise ValueError("a gripper target needs a gripper")
            start = self.gripper.target
            s = np.arange(1, n + 1) / n
            pos = start.position + s[:, None] * (gripper_target.position - start.position)
            end = tuple(map(float, gripper_target.orientation))
            if np.array_equal(start.orientation, gripper_target.orientation):
                orns = [end] * n
            else:
                orns = [tuple(slerp(start.orientation, gripper_target.orientation, si)) for si in s]
            path = (pos.tolist(), orns)
        for k in range(n):
            if path is not None and self.gripper is not None:
                self.gripper.drive(path[0][k], path[1][k])
            stress, new = self.step_physics()
            np.maximum(peak, stress, out=peak)
            freed.extend(new)
        if path is not None and self.gripper is not None:
            self.gripper.target = Pose(np.asarray(path[0][-1]), np.asarray(path[1][-1]))
        return StepLog(peak, freed)

    def settle(self, seconds: float) -> None:
        for _ in range(round(seconds / self.world.dt_s)):
            self.step_physics()

    # -- readings
    def grip_forces(self, mushroom_id: int) -> np.ndarray:
        """Normal force of each finger on the cap of ``mushroom_id`` (N)."""
        if self.gripper is None:
            return np.zeros(2)
        return self.gripper.finger_forces(self.mushroom(mushroom_id).body, CAP_LINK)

    # -- state
    def save(self) -> SimState:
        """Save the whole state in memory (the engine's, ~1 ms, and the Python-side flags)."""
        return self.flags(self.world.save_state())

    def flags(self, bullet_id: int = -1) -> SimState:
        """The Python-side part of the state, which the engine does not keep: which mushrooms
        are attached (and where their chains are locked), the gripper's commands, the clock."""
        g = self.gripper
        return SimState(
            bullet_id=bullet_id, time_s=self.world.time_s,
            attached=tuple(m.attached for m in self.mushrooms),
            lock_q=tuple(m.lock_q.copy() for m in self.mushrooms), failures=tuple(self.failures),
            gripper=None if g is None else (g.target, g.grip_force_N, g.finger_target_m))

    def restore(self, state: SimState) -> None:
        """Bring back a saved state exactly, including attachment and the gripper's commands."""
        self.world.restore_state(state.bullet_id)
        self.apply_flags(state)

    def apply_flags(self, state: SimState) -> None:
        """Re-sync the Python-side flags (and the engine settings they imply) to ``state``;
        used after an engine restore, in memory or from a file."""
        self.world.time_s = state.time_s
        for m, attached, lock_q in zip(self.mushrooms, state.attached, state.lock_q, strict=True):
            if attached and not m.attached:
                m.reattach()
            elif not attached and (m.attached or not np.array_equal(m.lock_q, lock_q)):
                # (re-)detaching costs ~1 ms of motor commands; skip it when the engine already
                # has this mushroom detached and locked where the state wants it
                m.detach(lock_q)
        self.failures = list(state.failures) if state.failures else [None] * len(self.mushrooms)
        if self.gripper is not None and state.gripper is not None:
            self.gripper.resync(*state.gripper)

    def discard(self, state: SimState) -> None:
        self.world.remove_state(state.bullet_id)

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> BedSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
