"""Virtual load experiments on one MuJoCo mushroom: the counterpart of ``sim/experiments.py``.

The same protocol (an isolated mushroom in zero gravity, a load ramped linearly over
``duration_s``, the response read from the root joints after every physics step, the root
checked against S_y after every step), so that both engines are held to the same formulas.
The hand is in the model but parked 1 m above the bed.
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from ..config import Config
from ..mushroom.loads import LoadResponse
from ..mushroom.model import root_stress
from ..scene import Bed, MushroomSpec, Scene
from .model import build_uproot_model, hold_timeconst_s

_JOINT = {"axial": 0, "bend": 1, "twist": 3, "side": 1}


def ramp_load(spec: MushroomSpec, cfg: Config, mode: str, peak: float, duration_s: float = 2.0,
              lever_m: float | None = None) -> LoadResponse:
    """Ramp a load from 0 to ``peak`` over ``duration_s`` (modes as ``sim.experiments.ramp_load``)."""
    if mode not in _JOINT:
        raise ValueError(f"unknown mode {mode!r}")
    cfg = cfg.replace(sim={"gravity_m_s2": 0.0})
    centred = MushroomSpec(id=spec.id, position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0),
                           cap_diameter=spec.cap_diameter, cap_height=spec.cap_height,
                           stem_diameter=spec.stem_diameter, stem_height=spec.stem_height,
                           mass=spec.mass, material=spec.material)
    # the constraint softness of the planner's master (MjUprootSim)
    um = build_uproot_model(Scene(Bed(), (centred,)), cfg, (np.array([0.0, 0.0, 1.0]), np.array([1.0, 0, 0, 0])),
                            cfg.gripper.max_opening_m, cfg.sim.physics_dt_s, hold_timeconst_s(cfg))
    model, data = um.model, um.initial_data()
    mi = um.mushrooms[0]
    stem = model.body("stem_0").id
    mat = centred.material_config(cfg.mushroom)
    props = centred.mass_properties(mat)
    cap_com = centred.mass_properties(mat, "cap").com_m
    n = round(duration_s / cfg.sim.physics_dt_s)
    j = _JOINT[mode]
    loads, resp, vm = np.zeros(n), np.zeros(n), np.zeros(n)
    detach = None
    for i in range(n):
        load = peak * (i + 1) / n
        rot = Rotation.from_quat(data.xquat[stem][[1, 2, 3, 0]])
        origin = data.xpos[stem]
        com = origin + rot.apply(props.com_m)
        force, torque = np.zeros(3), np.zeros(3)
        if mode == "axial":
            force = rot.apply([0.0, 0.0, load])
            torque = np.cross(origin + rot.apply(cap_com) - com, force)
        elif mode == "bend":
            torque = rot.apply([load, 0.0, 0.0])
        elif mode == "twist":
            torque = rot.apply([0.0, 0.0, load])
        else:
            lever = centred.stem_height if lever_m is None else lever_m
            force = rot.apply([0.0, -load, 0.0])
            torque = np.cross(origin + rot.apply([0.0, 0.0, lever]) - com, force)
        data.xfrc_applied[stem] = np.r_[force, torque]
        mujoco.mj_step(model, data)
        q = data.qpos[mi.chain_qpos:mi.chain_qpos + 4]
        spring = mi.kp * (q - mi.rest)
        stress = root_stress(spring[0], np.hypot(spring[1], spring[2]), spring[3], centred.stem_diameter)[3]
        loads[i], resp[i], vm[i] = load, q[j] - mi.rest[j], float(stress)
        if vm[i] > mat.yield_stress_Pa:
            detach = i
            break
    end = n if detach is None else detach + 1
    return LoadResponse(loads[:end], resp[:end], vm[:end], detach)
