"""The uprooting scene as a MuJoCo model, generated from a ``Scene`` and a ``Config`` with ``MjSpec``.

The same mechanics as the PyBullet engine (``sim/``), in MuJoCo's terms:

Mushroom (paper Fig. 2, eq. 1)
    A chain from a fixed base at the mushroom's bed pose, axes in its local frame (stem = +z):
    ``slide x -> slide y -> slide z -> hinge x -> hinge y -> hinge z -> stem``. Slide z and the three
    hinges are the root's prismatic and spherical modes, as in PyBullet; the stem body carries the
    whole mushroom's mass and both shapes. Slides x and y are the casing's hold on the root: two
    joint equalities keep them at 0 while the root is attached and are switched off through
    ``mjData.eq_active`` when it fails (eq. 3); the six joints then leave the mushroom free.
    (A 1 g root body welded to the world, as in PyBullet, rang against the pull spring and
    grew unstable at a 1 ms step: the spring's mode on a 1 g body is ~950 rad/s.)
    Each root joint's spring and damper is a general actuator with an affine gain,
    ``force = ctrl (K (rest - q) - C q_dot)``: with ``ctrl = 1`` it is eq. 1's spring about the
    weight-loaded rest position with damping ``C = zeta 2 sqrt(K m)`` (near critical), with
    ``ctrl = 0`` it is off (after failure), so switching it is a control, not a change of the model,
    and a rollout can do it. ``implicitfast`` integrates the damping implicitly (it takes the
    actuators' velocity derivatives). The damping must go off with the spring: the joints hang from
    the casing's frame, and a damper left on them held a freed cap back like a 10 N s/m dashpot
    to the world (at mu 0.3 it slid 36 mm out of a 2 N grip in a 0.6 s lift).
    The elastic wrench is ``K (q - rest)`` from the joint positions, as in PyBullet.

Hand (the Franka hand's geometry, ``sim/gripper.py``)
    A free body welded to a mocap body (``flange_target``): the planner moves the mocap body, the
    weld pulls the hand after it, as PyBullet's flange constraint does. Two slide fingers, coupled
    by a joint equality (the hand's rack), each driven by a motor with ``ctrl = -F / 2``: a force-
    limited close whose squeeze on a held cap is the commanded total ``F``. A touch sensor on each
    finger pad reads the normal force of the contacts on it.

Contacts
    Elliptic friction cones with ``impratio`` 10 (the default pyramidal cone let a gripped cap creep
    centimetres under a slow pull; the elliptic cone holds it), Newton solver, no warm start (so a
    rollout from a recorded state is an exact function of that state: ``uproot.py`` resumes
    samples from recorded states after a root failure). Every contact of a cap or stem with the
    hand or another mushroom is an explicit pair (``_contact_pairs``) whose friction is the
    *product* of the two bodies' frictions, as PyBullet combines them (MuJoCo's own rule takes the
    larger of two geoms'): a finger (1.0) on a cap of friction 0.3 grips with 0.3, two caps touch
    with 0.3^2, as in PyBullet. The casing's contacts use its friction times the configured cap
    friction (0.8 x 0.3 where PyBullet has 0.8 x the mushroom's own). condim 3: PyBullet's
    spinning frictions multiply too (0.001 x 0.001 m), which is nothing, so torsion is left out.
    The contact softness is a time constant (``solref``, the same as the hard equalities': twice
    the coarser of the master's and the rollouts' step), not PyBullet's c_k, c_d: given to MuJoCo
    directly (a negative ``solref``), 3000 N/m made the contact depend on the step, and 2 ms
    samples' root stress lagged the 1 ms master's by 11% of S_y in a pull; with the time constant
    they agree within 1%.
    noslip iterations and a higher ``impratio`` (100) were tried and changed neither the
    slip tests nor that lag, at 10-30% more time per step.
    The equalities meant to be rigid (the casing's hold on a root's base, the hand's weld to the
    arm) share that time constant, at MuJoCo's default impedance; the fingers' rack has MuJoCo's
    defaults throughout (20 ms). ``mujoco.hold_impedance`` > 0 gives all three that impedance
    (``solimp`` dmin = dmax) and the rack the shared time constant. A constraint of impedance d
    gives under a steady load by (1 - d) / d times what its time constant alone would let it
    (MuJoCo mixes the accelerations, d of the reference and 1 - d of the unconstrained one), 52x
    less at 0.999 than at the default 0.95. At the defaults a rooted cap held in the fingers
    while the hand turned across the closing axis pushed its root's base up to 1.6 mm sideways
    and the fingers' midpoint up to 0.8 mm, and turned with the hand (36-88% of a 6 deg turn),
    where PyBullet's rigid constraints keep it in place and the pads turn about it (2-12%); at
    0.999 the master's cap follows 2-6%, at the same cost per step (``benchmarks/grip_twist.py``).
    Its plans harvested no more ready caps on the rough beds (docs/beds.md), so the default stays.
    The touch sensor reads every contact within 2 mm of a pad's inner face, and, recorded by
    ``mujoco.rollout``, the forces of the last physics step (computed from the state before it).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from ..config import Config
from ..hand import FINGER_JOINT_Z_M, HAND_HALF_EXTENTS
from ..mushroom.geometry import cap_points
from ..mushroom.model import RootStiffness, root_stiffness
from ..scene import Bed, MushroomSpec, Scene, stem_contact_gap_m

CASING_THICKNESS_M = 0.02
LINK_MASS_KG = 1e-4          # the shapeless chain links
LINK_INERTIA = 1e-7
FINGER_DAMPING_NS_M = 20.0   # slows the close to ~0.05-0.15 m/s (PyBullet's finger speed limit)
IMPRATIO = 10.0
BULLET_DEFAULT_FRICTION = 0.5     # PyBullet's lateral friction of a body that sets none (the hand's box)
PAD_SENSOR_HALF_M = 0.002         # the touch sensor's reach either side of a finger pad's inner face
#: weld data: anchor at the body's origin, relative pose taken from the start configuration
#: (a zero quaternion), torque scale 1
WELD_AT_START = [0.0] * 10 + [1.0, 0.0]


def _wxyz(q_xyzw: np.ndarray | tuple[float, ...]) -> list[float]:
    q = np.asarray(q_xyzw, dtype=float)
    return [float(q[3]), float(q[0]), float(q[1]), float(q[2])]


@dataclass(frozen=True)
class MushroomIndex:
    """Where one mushroom lives in the compiled model (indices into qpos, ctrl, eq_active, ...)."""

    spec: MushroomSpec
    base_qpos: int       # first of the 6 chain joints: slide x, y (held), slide z, hinge x, y, z (the root)
    chain_qpos: int      # first of the 4 root joints (slide z, hinge x, y, z)
    spring_ctrl: int     # first of the 4 spring gates
    hold_eq: int         # first of the 2 joint equalities that hold the base to the casing
    stiffness: RootStiffness
    kp: np.ndarray       # (4,) spring constants
    rest: np.ndarray     # (4,) rest positions (weight-loaded equilibrium)


@dataclass(frozen=True)
class UprootModel:
    """A compiled uprooting model and the indices the rollouts need."""

    model: mujoco.MjModel
    mushrooms: tuple[MushroomIndex, ...]
    hand_qpos: int       # the hand's free joint (pos, quat wxyz)
    finger_qpos: tuple[int, int]
    finger_ctrl: tuple[int, int]
    touch_sensor: tuple[int, int]  # sensordata addresses of the two finger touch sensors
    n_eq: int
    opening_m: float

    def initial_data(self) -> mujoco.MjData:
        """The model's start: every root attached with its springs on, the fingers open."""
        d = mujoco.MjData(self.model)
        for f in self.finger_qpos:
            d.qpos[f] = self.opening_m / 2.0
        for m in self.mushrooms:
            d.ctrl[m.spring_ctrl:m.spring_ctrl + 4] = 1.0
        mujoco.mj_forward(self.model, d)
        return d


def _mushroom(spec_mj: mujoco.MjSpec, m: MushroomSpec, cfg: Config, i: int, solref: list[float], bed: Bed,
              hard: dict[str, list[float]]) -> tuple[RootStiffness, np.ndarray, np.ndarray]:
    mat = m.material_config(cfg.mushroom)
    k = root_stiffness(m.stem_diameter, mat)
    props = m.mass_properties(mat)
    zc = float(props.com_m[2])
    inertia_bend = float(props.inertia_kg_m2[0]) + props.mass_kg * zc * zc
    kp = np.array([k.pull_N_m, k.bend_Nm_rad, k.bend_Nm_rad, k.rot_Nm_rad])
    eff = np.array([props.mass_kg, inertia_bend, inertia_bend, float(props.inertia_kg_m2[2])])
    kd = mat.damping_ratio * 2.0 * np.sqrt(kp * eff)
    g = cfg.sim.gravity_m_s2
    g_local = Rotation.from_quat(m.orientation).inv().apply([0.0, 0.0, -g])
    weight = props.mass_kg * g_local
    torque = np.cross(props.com_m, weight)
    chain = 3 * LINK_MASS_KG * g_local[2]  # the links above the prismatic joint
    rest = np.array([-(weight[2] + chain) / k.pull_N_m, -torque[0] / k.bend_Nm_rad, -torque[1] / k.bend_Nm_rad, 0.0])

    base = spec_mj.worldbody.add_body(name=f"root_{i}", pos=list(map(float, m.position)), quat=_wxyz(m.orientation))
    parent = base
    axes = ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1])
    kinds = (mujoco.mjtJoint.mjJNT_SLIDE,) * 3 + (mujoco.mjtJoint.mjJNT_HINGE,) * 3
    for j, (axis, kind) in enumerate(zip(axes, kinds, strict=True)):
        last = j == 5
        body = parent.add_body(name=f"stem_{i}" if last else f"link_{i}_{j}", pos=[0, 0, 0])
        if last:
            body.mass, body.ipos = props.mass_kg, [0.0, 0.0, zc]
            body.inertia = list(map(float, props.inertia_kg_m2))
        else:
            body.mass, body.inertia = LINK_MASS_KG, [LINK_INERTIA] * 3
        body.explicitinertial = True
        body.add_joint(name=f"root_{i}_j{j}", type=kind, axis=axis)
        parent = body
    stem = parent
    gap = stem_contact_gap_m(bed, m, cfg.sim.stem_contact_gap_m)  # as PyBullet's: clear of a rough casing too
    stem_len = m.stem_height - gap
    # touches the casing by MuJoCo's own collision (its broad phase prunes the far pairs); every
    # other contact of a mushroom is an explicit pair (``_contact_pairs``)
    contact = {"contype": 1, "conaffinity": 0}
    stem.add_geom(name=f"stem_{i}_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  size=[m.stem_diameter / 2.0, stem_len / 2.0, 0.0], pos=[0, 0, gap + stem_len / 2.0],
                  rgba=[0.97, 0.95, 0.9, 1.0], mass=0.0, **contact)
    pts = cap_points(m.cap_diameter, m.cap_height, z0=m.stem_height, rings=4, segments=16)
    spec_mj.add_mesh(name=f"cap_{i}_mesh", uservert=pts.ravel().tolist())
    stem.add_geom(name=f"cap_{i}_geom", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"cap_{i}_mesh",
                  rgba=[0.93, 0.88, 0.78, 1.0], mass=0.0, **contact)
    for j in range(4):
        spec_mj.add_actuator(name=f"root_{i}_spring{j}", target=f"root_{i}_j{j + 2}",
                             trntype=mujoco.mjtTrn.mjTRN_JOINT, gaintype=mujoco.mjtGain.mjGAIN_AFFINE,
                             gainprm=[float(kp[j] * rest[j]), float(-kp[j]), float(-kd[j])] + [0.0] * 7,
                             biastype=mujoco.mjtBias.mjBIAS_NONE, ctrllimited=True, ctrlrange=[0.0, 1.0])
    for j in range(2):  # the casing holds the root's base: its sideways slides at 0 while attached
        spec_mj.add_equality(name=f"root_{i}_hold{j}", type=mujoco.mjtEq.mjEQ_JOINT, objtype=mujoco.mjtObj.mjOBJ_JOINT,
                             name1=f"root_{i}_j{j}", data=[0.0] * 12, **hard)
    return k, kp, rest


def add_casing(s: mujoco.MjSpec, bed: Bed, cfg: Config, solref: list[float]) -> None:
    """The casing geom ("casing"): a flat bed's a box whose top is ``casing_height``, a rough
    bed's a height field (``_add_heightfield``); it collides with every geom of contype 1 (the
    stems, caps and hand) with its own friction (priority 1) and softness ``solref``."""
    casing = {"rgba": [0.36, 0.27, 0.2, 1.0], "contype": 0, "conaffinity": 1, "priority": 1, "solref": solref,
              "friction": [cfg.sim.casing_friction * cfg.mushroom.cap_lateral_friction, 0.0, 0.0]}
    if bed.casing.is_flat:
        half = [bed.size[0] / 2.0 + 0.05, bed.size[1] / 2.0 + 0.05, CASING_THICKNESS_M / 2.0]
        s.worldbody.add_geom(name="casing", type=mujoco.mjtGeom.mjGEOM_BOX, size=half,
                             pos=[0.0, 0.0, bed.casing_height - CASING_THICKNESS_M / 2.0], **casing)
    else:
        _add_heightfield(s, bed, casing)


def _add_heightfield(s: mujoco.MjSpec, bed: Bed, casing: dict) -> None:
    """A rough casing as an hfield geom with the samples of ``bed.surface.grid()`` (PyBullet's too).

    MuJoCo's hfield (``size = (radius_x, radius_y, elevation_z, base_z)``) spans
    ``[-radius_x, radius_x] x [-radius_y, radius_y]`` about its geom, row ``r`` at
    ``y = -radius_y + 2 radius_y r / (nrow - 1)``, column ``c`` likewise in x (row-major data: the
    grid's x-fastest order), and normalises its data to [0, 1] on compiling: the surface is
    ``geom z + data * elevation_z``, with a solid ``base_z`` thick below the geom's z. So the data
    are the heights less their lowest, over their range, the geom sits at the lowest height and
    ``elevation_z`` is the range. Between samples MuJoCo reads two triangles per cell (prisms),
    as PyBullet does. It collides with the stems, caps and hand like the flat box (same
    contype, conaffinity, priority, friction, solref). MuJoCo collides a convex geom with the
    hfield's prisms (a cell's triangle down to the base), so a body smaller than a cell or two
    that hits it fast can be pushed out through a prism's side: a 4 mm cube dropped 5 cm sank
    4-12 mm at a 1 ms step (none at 5 ms, nor a 20 mm cube, nor in PyBullet); harvest-size caps
    are ten cells across, and a standing pin never touches the casing (``stem_contact_gap_m``)."""
    grid = bed.surface.grid()
    lo, hi = grid.z_range
    rx, ry = grid.half_extent_m
    span = max(hi - lo, 1e-9)
    s.add_hfield(name="casing_hfield", nrow=len(grid.y), ncol=len(grid.x), size=[rx, ry, span, CASING_THICKNESS_M],
                 userdata=((grid.z - lo) / span).ravel().tolist())
    s.worldbody.add_geom(name="casing", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="casing_hfield",
                         pos=[0.0, 0.0, lo], **casing)


def rollout_dt_s(cfg: Config) -> float:
    """MuJoCo's rollout physics step: ``mujoco.rollout_physics_dt_s``, else ``mppi``'s, else the master's."""
    return cfg.mujoco.rollout_physics_dt_s or cfg.mppi.rollout_physics_dt_s or cfg.sim.physics_dt_s


def hold_timeconst_s(cfg: Config) -> float:
    """One constraint softness for a master and its samples: twice the coarser of their steps."""
    return 2.0 * max(rollout_dt_s(cfg), cfg.sim.physics_dt_s)


def _contact_pairs(s: mujoco.MjSpec, scene: Scene, cfg: Config, solref: list[float]) -> None:
    """The contacts that hold, push and squeeze caps, as explicit pairs with PyBullet's friction:
    the *product* of the two bodies' frictions (MuJoCo would take the larger of two geoms'): the
    hand and each finger with every stem and cap, and the mushrooms with each other. The casing
    collides by MuJoCo's own rule (its broad phase prunes the far pairs: as pairs with the casing,
    which bounds everything, a step cost 24 instead of 14 us) with one friction, its own times the
    configured cap friction (a cap lying on it; a mushroom's own value may differ by the spread)."""
    g = cfg.gripper
    bullet_mu = {"hand_geom": BULLET_DEFAULT_FRICTION,
                 "finger_left_geom": g.finger_friction, "finger_right_geom": g.finger_friction}
    parts: list[list[str]] = []
    for i, m in enumerate(scene.mushrooms):
        mu = m.material_config(cfg.mushroom).cap_lateral_friction
        bullet_mu[f"stem_{i}_geom"] = bullet_mu[f"cap_{i}_geom"] = mu
        parts.append([f"stem_{i}_geom", f"cap_{i}_geom"])
    hand = ["hand_geom", "finger_left_geom", "finger_right_geom"]

    def pair(a: str, b: str) -> None:
        mu = bullet_mu[a] * bullet_mu[b]
        s.add_pair(geomname1=a, geomname2=b, condim=3, friction=[mu, mu, 0.0, 0.0, 0.0], solref=solref)

    for i, mine in enumerate(parts):
        for geom in mine:
            for a in hand:
                pair(a, geom)
            for other in parts[i + 1:]:
                for b in other:
                    pair(geom, b)


def _joint_qpos(model: mujoco.MjModel, name: str) -> int:
    return int(model.joint(name).qposadr[0])


def _sensor_adr(model: mujoco.MjModel, name: str) -> int:
    return int(model.sensor_adr[model.sensor(name).id])


def build_uproot_model(scene: Scene, cfg: Config, hand_pose: tuple[np.ndarray, np.ndarray],
                       opening_m: float, physics_dt_s: float, hold_timeconst_s: float | None = None) -> UprootModel:
    """The MuJoCo model of ``scene`` with the hand at the flange pose ``hand_pose`` (position,
    quaternion xyzw), its fingers ``opening_m`` apart, stepped at ``physics_dt_s``.

    ``hold_timeconst_s`` is the time constant of the hard equalities (the hand's weld to its
    target, the casing's hold on each root; default ``2 physics_dt_s``, MuJoCo's least): a master
    and its coarser rollouts must share it, or the rollouts' hand lags its target more than the
    master's (MuJoCo stiffens a constraint no further than its step allows)."""
    tc = 2.0 * physics_dt_s if hold_timeconst_s is None else max(hold_timeconst_s, 2.0 * physics_dt_s)
    solref = [tc, 1.0]
    imp = cfg.mujoco.hold_impedance
    # the equalities meant to be rigid: at 0, MuJoCo's default impedance (and for the rack MuJoCo's default
    # time constant too); else the given impedance on all three
    hard = {"solref": solref} if imp == 0.0 else {"solref": solref, "solimp": [imp, imp, 0.001, 0.5, 2.0]}
    rack = {} if imp == 0.0 else hard
    s = mujoco.MjSpec()
    s.modelname = "uproot"
    o = s.option
    o.timestep = physics_dt_s
    o.gravity = [0.0, 0.0, -cfg.sim.gravity_m_s2]
    o.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    o.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    o.impratio = IMPRATIO
    o.solver = mujoco.mjtSolver.mjSOL_NEWTON
    o.iterations = 50
    o.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    bed = scene.bed
    add_casing(s, bed, cfg, solref)
    stiff = [_mushroom(s, m, cfg, i, solref, bed, hard) for i, m in enumerate(scene.mushrooms)]

    g = cfg.gripper
    pos, quat = hand_pose
    s.worldbody.add_body(name="flange_target", mocap=True, pos=list(map(float, pos)), quat=_wxyz(quat))
    hand = s.worldbody.add_body(name="hand", pos=list(map(float, pos)), quat=_wxyz(quat))
    hand.add_freejoint(name="hand_free")
    hand_z = FINGER_JOINT_Z_M - HAND_HALF_EXTENTS[2]
    hand.add_geom(name="hand_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(HAND_HALF_EXTENTS),
                  pos=[0, 0, hand_z], mass=g.hand_mass_kg, contype=1, conaffinity=0)
    half_f = [g.finger_width_m / 2.0, g.finger_thickness_m / 2.0, g.finger_length_m / 2.0]
    for side, name in ((1.0, "left"), (-1.0, "right")):
        f = hand.add_body(name=f"finger_{name}", pos=[0, 0, FINGER_JOINT_Z_M])
        f.add_joint(name=f"finger_{name}_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, side, 0],
                    range=[0.0, g.max_opening_m / 2.0], limited=True, damping=FINGER_DAMPING_NS_M)
        centre = [0.0, side * g.finger_thickness_m / 2.0, g.finger_length_m / 2.0]
        f.add_geom(name=f"finger_{name}_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=half_f, pos=centre,
                   mass=g.finger_mass_kg, rgba=[0.25, 0.25, 0.28, 1], contype=1, conaffinity=0)
        # the pad's inner face (towards the other finger, at y = 0 of the finger) +-2 mm: what
        # touches it is the cap between the fingers, not a neighbour against the outer face
        pad = [half_f[0] * 1.2, PAD_SENSOR_HALF_M, half_f[2] * 1.2]
        f.add_site(name=f"pad_{name}", type=mujoco.mjtGeom.mjGEOM_BOX, size=pad,
                   pos=[0.0, 0.0, g.finger_length_m / 2.0])
        s.add_actuator(name=f"finger_{name}_motor", target=f"finger_{name}_slide", trntype=mujoco.mjtTrn.mjTRN_JOINT,
                       gaintype=mujoco.mjtGain.mjGAIN_FIXED, gainprm=[1.0] + [0.0] * 9,
                       biastype=mujoco.mjtBias.mjBIAS_NONE, ctrllimited=True,
                       ctrlrange=[-g.finger_max_force_N, g.finger_max_force_N])
        s.add_sensor(name=f"touch_{name}", type=mujoco.mjtSensor.mjSENS_TOUCH, objtype=mujoco.mjtObj.mjOBJ_SITE,
                     objname=f"pad_{name}")
    s.add_equality(name="finger_coupling", type=mujoco.mjtEq.mjEQ_JOINT, objtype=mujoco.mjtObj.mjOBJ_JOINT,
                   name1="finger_left_slide", name2="finger_right_slide", data=[0.0, 1.0] + [0.0] * 10,
                   **rack)
    s.add_equality(name="hand_weld", type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
                   name1="hand", name2="flange_target", data=WELD_AT_START, **hard)
    _contact_pairs(s, scene, cfg, solref)
    model = s.compile()

    index = []
    for i, (m, (k, kp, rest)) in enumerate(zip(scene.mushrooms, stiff, strict=True)):
        j0 = model.joint(f"root_{i}_j0")
        spring = int(model.actuator(f"root_{i}_spring0").id)
        hold = int(model.equality(f"root_{i}_hold0").id)
        index.append(MushroomIndex(m, int(j0.qposadr[0]), int(j0.qposadr[0]) + 2, spring, hold, k, kp, rest))
    return UprootModel(
        model=model, mushrooms=tuple(index), hand_qpos=int(model.joint("hand_free").qposadr[0]),
        finger_qpos=(_joint_qpos(model, "finger_left_slide"), _joint_qpos(model, "finger_right_slide")),
        finger_ctrl=(int(model.actuator("finger_left_motor").id), int(model.actuator("finger_right_motor").id)),
        touch_sensor=(_sensor_adr(model, "touch_left"), _sensor_adr(model, "touch_right")),
        n_eq=int(model.neq), opening_m=float(opening_m))


