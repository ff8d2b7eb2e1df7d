"""Virtual experiments on one simulated mushroom: stiffness and failure under slowly applied loads.

These are the simulation's counterpart of the paper's stress-strain trials (Fig. 4) and the
check that the engine realises the model of ``mushroom/model.py``: a load ramped slowly (quasi-
static, the damping near critical) on an isolated mushroom (gravity off, nothing touching it),
the response read from the root joints, the slope fitted by least squares.

- axial: a force along the stem axis at the cap's centre of mass; response: the prismatic joint.
- bending: a pure moment about the mushroom's local x axis; response: the revolute-x joint.
- torsion: a pure moment about the stem axis; response: the revolute-z joint.
- side failure: a force perpendicular to the stem at height ``lever`` on the stem axis.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import Config
from ..mushroom.loads import LoadResponse
from ..scene import Bed, MushroomSpec, Scene
from .mushroom import CAP_LINK, SimMushroom
from .world import BedSim


def _isolated(spec: MushroomSpec, cfg: Config) -> BedSim:
    """A one-mushroom sim in zero gravity: the root alone carries the applied load."""
    cfg = cfg.replace(sim={"gravity_m_s2": 0.0})
    centred = MushroomSpec(id=spec.id, position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0),
                           cap_diameter=spec.cap_diameter, cap_height=spec.cap_height,
                           stem_diameter=spec.stem_diameter, stem_height=spec.stem_height,
                           mass=spec.mass, material=spec.material)
    return BedSim(Scene(Bed(), (centred,)), cfg)


def ramp_load(spec: MushroomSpec, cfg: Config, mode: str, peak: float, duration_s: float = 2.0,
              lever_m: float | None = None) -> LoadResponse:
    """Ramp a load linearly from 0 to ``peak`` over ``duration_s`` and record the response.

    ``mode``: "axial" (force, N), "bend" (moment, N m), "twist" (moment, N m) or "side"
    (force perpendicular to the stem at ``lever_m`` above the root, N)."""
    sim = _isolated(spec, cfg)
    try:
        m: SimMushroom = sim.mushrooms[0]
        n = round(duration_s / cfg.sim.physics_dt_s)
        joint = {"axial": 0, "bend": 1, "twist": 3, "side": 1}[mode]
        loads, resp, vm = np.zeros(n), np.zeros(n), np.zeros(n)
        detach = None
        com_cap = m.cap_props.com_m
        for i in range(n):
            load = peak * (i + 1) / n
            rot = Rotation.from_quat(m.stem_pose().orientation)
            if mode == "axial":
                point = m.stem_pose().position + rot.apply(com_cap)
                m.body.apply_force(CAP_LINK, rot.apply([0.0, 0.0, load]), point)
            elif mode == "bend":
                m.body.apply_torque(CAP_LINK, [load, 0.0, 0.0], local=True)
            elif mode == "twist":
                m.body.apply_torque(CAP_LINK, [0.0, 0.0, load], local=True)
            elif mode == "side":
                lever = spec.stem_height if lever_m is None else lever_m
                point = m.stem_pose().position + rot.apply([0.0, 0.0, lever])
                # -y in the stem frame bends about +x (right-hand rule: z x (-y) = +x)
                m.body.apply_force(CAP_LINK, rot.apply([0.0, -load, 0.0]), point)
            else:
                raise ValueError(f"unknown mode {mode!r}")
            was_attached = m.attached
            stress, _ = sim.step_physics()
            q = m.joint_positions()
            loads[i], resp[i], vm[i] = load, q[joint] - m.rest[joint], stress[0]
            if was_attached and not m.attached:
                detach = i
                break
        end = n if detach is None else detach + 1
        return LoadResponse(loads[:end], resp[:end], vm[:end], detach)
    finally:
        sim.close()


def measure_stiffness(spec: MushroomSpec, cfg: Config,
                      ramp: Callable[..., LoadResponse] | None = None) -> dict[str, float]:
    """Simulated K_pull (N/m), K_bend (N m/rad) and K_rot (N m/rad) of ``spec`` under ``cfg``,
    each from a ramp to half the failure load (``ramp``: another engine's ``ramp_load``)."""
    ramp = ramp_load if ramp is None else ramp
    from ..mushroom.model import RootSection, pull_failure_force_N, twist_failure_torque_Nm

    mat = spec.material_config(cfg.mushroom)
    sec = RootSection(spec.stem_diameter)
    pull = 0.5 * pull_failure_force_N(spec.stem_diameter, mat)
    bend = 0.5 * mat.yield_stress_Pa * sec.second_moment_m4 / sec.fibre_m
    twist = 0.5 * twist_failure_torque_Nm(spec.stem_diameter, mat)
    return {
        "pull_N_m": ramp(spec, cfg, "axial", pull).slope(),
        "bend_Nm_rad": ramp(spec, cfg, "bend", bend).slope(),
        "rot_Nm_rad": ramp(spec, cfg, "twist", twist).slope(),
    }
