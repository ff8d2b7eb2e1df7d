"""Both physics engines held to the same acceptance tests: the model's formulas (eq. 1-3), the AB
window at f_safe, a bed at rest, restore and replay, and (MuJoCo) the batched failure scheme
against a step-by-step reference. The PyBullet-only details stay in test_sim_physics.py."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mushroom_harvest.config import Config
from mushroom_harvest.mjsim import experiments as mj_experiments
from mushroom_harvest.mjsim.uproot import CONTROL_SPEC, MjUprootSim
from mushroom_harvest.mushroom.model import pull_failure_force_N, root_stiffness, side_failure_force_N
from mushroom_harvest.planning.planner import ENGINES, make_master
from mushroom_harvest.scene import Scene, default_mushroom, generate_bed, single_mushroom_scene
from mushroom_harvest.sim import experiments as bullet_experiments
from mushroom_harvest.sim.experiments import measure_stiffness
from mushroom_harvest.sim.world import BedSim
from mushroom_harvest.task import HAND_QUAT, Q

RAMPS = {"pybullet": bullet_experiments.ramp_load, "mujoco": mj_experiments.ramp_load}
SIZES = {"45mm": default_mushroom(),
         "52mm": default_mushroom(cap_diameter=0.052, cap_height=0.024, stem_diameter=0.018, stem_height=0.04)}


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("size", list(SIZES))
def test_stiffness_slopes_match_eq1(engine: str, size: str) -> None:
    cfg, spec = Config(), SIZES[size]
    want = root_stiffness(spec.stem_diameter, cfg.mushroom)
    got = measure_stiffness(spec, cfg, RAMPS[engine])
    assert got["pull_N_m"] == pytest.approx(want.pull_N_m, rel=0.05)
    assert got["bend_Nm_rad"] == pytest.approx(want.bend_Nm_rad, rel=0.05)
    assert got["rot_Nm_rad"] == pytest.approx(want.rot_Nm_rad, rel=0.05)


@pytest.mark.parametrize("engine", ENGINES)
def test_pull_and_side_failure_loads(engine: str) -> None:
    """A pull fails at S_y A, a side force at S_y I / (h c) (within 10%), in both engines."""
    cfg, spec = Config(), default_mushroom()
    f_pull = pull_failure_force_N(spec.stem_diameter, cfg.mushroom)
    r = RAMPS[engine](spec, cfg, "axial", 1.3 * f_pull, duration_s=6.0)
    assert r.detach_index is not None
    assert r.load[r.detach_index] == pytest.approx(f_pull, rel=0.10)
    assert np.all(r.von_mises_Pa[:r.detach_index] <= cfg.mushroom.yield_stress_Pa)
    for lever in (0.03, 0.045):
        f_side = side_failure_force_N(spec.stem_diameter, lever, cfg.mushroom)
        r = RAMPS[engine](spec, cfg, "side", 1.3 * f_side, duration_s=6.0, lever_m=lever)
        assert r.detach_index is not None
        assert r.load[r.detach_index] == pytest.approx(f_side, rel=0.10)


def _master(engine: str, friction: float, scene: Scene | None = None) -> Any:
    cfg = Config().replace(mushroom={"cap_lateral_friction": friction})
    return make_master(engine, scene or single_mushroom_scene(), 0, cfg, 1)


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("force_N", [1.0, 3.0, 6.0])
def test_the_fingers_squeeze_with_the_commanded_force(engine: str, force_N: float) -> None:
    u = _master(engine, 0.3)
    try:
        u.close_on_cap(force_N, settle_s=0.4)
        hold = np.r_[np.zeros(6), force_N / Config().gripper.f_safe_N]
        forces = [u.apply(hold)[Q["grip_N"]] for _ in range(10)]
        assert np.mean(forces) == pytest.approx(force_N, rel=0.10)
    finally:
        u.close()


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize(("friction", "detaches"), [(0.3, False), (1.0, True)])
def test_ab_window_pure_vertical_pull_at_safe_force(engine: str, friction: float, detaches: bool) -> None:
    """At f_safe total grip, a slow vertical pull slips off at cap friction 0.3 and uproots at 1.0."""
    u = _master(engine, friction)
    try:
        f_safe = Config().gripper.f_safe_N
        u.close_on_cap(f_safe)
        q0 = u.quantities()
        pull = np.r_[0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 1.0]  # 1 cm/s up, the squeeze at f_safe
        qs = np.array([u.apply(pull) for _ in range(300)])
        assert (not u.attached) == detaches
        rise = qs[-1, Q["apex_z"]] - q0[Q["apex_z"]]
        assert qs[-1, Q["tcp_z"]] - q0[Q["tcp_z"]] > 0.025   # the hand went up 3 cm
        if detaches:
            assert rise > 0.025            # ... and the cap came with it
        else:
            assert rise < 0.002            # ... and the cap stayed
    finally:
        u.close()


@pytest.mark.parametrize(("engine", "impedance", "rigid"), [("pybullet", None, True), ("mujoco", 0.999, True),
                                                          ("mujoco", None, False)])
def test_a_held_rooted_cap_turns_with_the_hand_only_where_the_holds_give(engine: str, impedance: float | None,
                                                                         rigid: bool) -> None:
    """The hand turns about 6 deg about the world x axis through the TCP (across the fingers'
    closing axis), holding the rooted default cap at friction 1.0 and 3 N. The root turns about its
    base, some 30 mm below the grip, so a cap that followed the hand would carry its grip point
    about 3 mm sideways, through a finger and the hand's rack. With rigid constraints (PyBullet's;
    MuJoCo's at ``mujoco.hold_impedance`` 0.999) the cap stays and the pads turn about it: it
    follows less than a fifth of the turn. MuJoCo's default impedance lets the root's base and
    the fingers give, and the cap follows more than half (documented in docs/beds.md)."""
    cfg = Config().replace(mushroom={"cap_lateral_friction": 1.0})
    if impedance is not None:
        cfg = cfg.replace(mujoco={"hold_impedance": impedance})
    u = make_master(engine, single_mushroom_scene(), 0, cfg, 1)
    try:
        grip_N = 3.0
        u.close_on_cap(grip_N)
        r0 = Rotation.from_quat(u.quantities()[HAND_QUAT])
        turn = np.r_[0.0, 0.0, 0.0, 0.3, 0.0, 0.0, grip_N / cfg.gripper.f_safe_N]
        for _ in range(40):
            q = u.apply(turn)
        hand_deg = np.degrees((Rotation.from_quat(q[HAND_QUAT]) * r0.inv()).magnitude())
        assert hand_deg > 5.5
        assert u.attached
        share = q[Q["tilt_deg"]] / hand_deg
        assert (share < 0.2) if rigid else (share > 0.5)
    finally:
        u.close()


@pytest.mark.parametrize("engine", ENGINES)
def test_a_generated_bed_left_alone_stays_put(engine: str) -> None:
    scene = generate_bed(10, seed=7)
    want = np.array([m.apex for m in scene.mushrooms])
    if engine == "pybullet":
        with BedSim(scene) as sim:
            sim.settle(2.0)
            apex = np.array([m.apex() for m in sim.mushrooms])
            attached = all(m.attached for m in sim.mushrooms)
    else:
        u = MjUprootSim(scene, scene.mushrooms[0].id, Config(), park_hand=True)
        try:
            np.testing.assert_allclose(u.apexes(), want, atol=1e-6)
            u.hold(2.0)
            apex, attached = u.apexes(), bool(u.attached_all.all())
        finally:
            u.close()
    assert attached
    assert np.linalg.norm(apex - want, axis=1).max() * 1e3 < 1.0


def _pull_actions(n: int) -> np.ndarray:
    a = np.zeros((n, 7))
    a[:, 2], a[:, 6] = 0.02, 1.0
    return a


@pytest.mark.parametrize("engine", ENGINES)
def test_restore_replays_the_trajectory_through_a_detachment(engine: str) -> None:
    u = _master(engine, 1.0)
    try:
        u.close_on_cap(3.0)
        state = u.save()
        first = np.array([u.apply(a) for a in _pull_actions(40)])
        t_first = u.failure.time_s
        assert not u.attached, "the pull should uproot the mushroom at friction 1.0"
        u.restore(state)
        assert u.attached
        second = np.array([u.apply(a) for a in _pull_actions(40)])
        assert np.abs(first - second).max() < 1e-9
        assert u.failure.time_s == pytest.approx(t_first)
    finally:
        u.close()


def test_mujoco_threads_give_bit_equal_rollouts() -> None:
    cfg = Config().replace(mushroom={"cap_lateral_friction": 1.0})
    rng = np.random.default_rng(1)
    actions = np.tile(_pull_actions(20), (12, 1, 1)) + rng.normal(0.0, 0.02, (12, 20, 7))
    out = []
    for threads in (1, 2):
        u = MjUprootSim(single_mushroom_scene(), 0, cfg, threads=threads)
        try:
            u.close_on_cap()
            out.append(u.rollouts(actions))
        finally:
            u.close()
    assert np.array_equal(out[0], out[1])
    assert (out[0][:, -1, Q["attached"]] < 0.5).any(), "some samples should detach"


def _stepped_reference(u: MjUprootSim, control: np.ndarray) -> np.ndarray:
    """Each sample stepped with ``mj_step`` in Python, the root checked after every physics step
    and released at once (what PyBullet's loop does): the states after every step."""
    um = u.rollout_model
    model, data = um.model, mujoco.MjData(um.model)
    nu = model.nu
    out = np.zeros((control.shape[0], control.shape[1], len(u.physics)))
    for k in range(control.shape[0]):
        mujoco.mj_setState(model, data, u.physics, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        alive = u.attached_all.copy()
        for t in range(control.shape[1]):
            row = control[k, t].copy()
            for i, m in enumerate(um.mushrooms):
                if not alive[i]:
                    row[m.spring_ctrl:m.spring_ctrl + 4] = 0.0
                    row[nu + m.hold_eq:nu + m.hold_eq + 2] = 0.0
            mujoco.mj_setState(model, data, row, CONTROL_SPEC)
            mujoco.mj_step(model, data)
            mujoco.mj_getState(model, data, out[k, t], mujoco.mjtState.mjSTATE_FULLPHYSICS)
            vm = u._von_mises(out[k, t])
            alive &= ~(vm > u._yield)
    return out


@pytest.mark.parametrize("neighbour", [False, True])
def test_mujoco_failure_scheme_equals_stepping_with_a_check_every_step(neighbour: bool) -> None:
    """Roll out attached, find each sample's first crossing of S_y, resume from there released:
    bit-equal to stepping one sample at a time with the check after every physics step, also
    where a second root (a neighbour pushed by the first) fails later in the same rollout."""
    from dataclasses import replace

    from mushroom_harvest.scene import Scene

    cfg = Config().replace(mushroom={"cap_lateral_friction": 1.0})
    a = default_mushroom()
    mushrooms = (a,) if not neighbour else (a, replace(default_mushroom((a.cap_diameter + 0.001, 0.0, 0.0)), id=1))
    u = MjUprootSim(Scene(single_mushroom_scene().bed, mushrooms), 0, cfg, threads=2)
    try:
        u.close_on_cap()
        rng = np.random.default_rng(3)
        actions = np.tile(_pull_actions(15), (6, 1, 1))
        actions[:, :, 0] = 0.08 if neighbour else 0.0          # push towards the neighbour
        actions[:, :, :3] += rng.normal(0.0, 0.02, (6, 15, 3))
        n_sub = round(cfg.sim.control_dt_s / u.rollout_model.model.opt.timestep)
        fpos, fquat, grip, *_ = u._flange_path(actions, n_sub)
        control = u._controls(u.rollout_model, grip, fpos, fquat, n_sub)
        want = _stepped_reference(u, control)
        traj, _ = u.simulate(u.rollout_model, u._roll_datas, u.physics, control.copy())
        assert (traj.fail_step[:, 0] >= 0).sum() >= 3, "most samples should tear the target out"
        if neighbour:
            assert (traj.fail_step[:, 1] >= 0).any(), "some should tear the neighbour out too"
        assert np.array_equal(traj.states, want)
    finally:
        u.close()


@pytest.mark.parametrize("axis", ["x", "y"])
def test_mujoco_a_released_mushroom_falls_over_and_comes_to_rest(axis: str) -> None:
    """After failure the six chain joints are the free mushroom's coordinates (no springs, no
    damping): a tilted mushroom whose root fails at once falls onto the casing and lies still,
    with no flinging and nothing singular (tilted about x or y, the second hinge's axis)."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    spec = replace(default_mushroom(), orientation=tuple(Rotation.from_euler(axis, 25, degrees=True).as_quat()))
    cfg = Config().replace(mushroom={"yield_stress_Pa": 10.0})   # its own weight breaks it
    u = MjUprootSim(Scene(single_mushroom_scene().bed, (spec,)), 0, cfg, park_hand=True)
    try:
        standing = u.apexes()[0].copy()
        path = []
        for _ in range(30):
            u.hold(0.05)
            path.append(u.apexes()[0].copy())
        path_mm = np.array(path) * 1e3
        assert not u.attached and np.isfinite(u.physics).all()
        assert path_mm[-1, 2] < standing[2] * 1e3 - 15.0                    # it fell over ...
        assert np.linalg.norm(path_mm[:, :2], axis=1).max() < 60.0          # ... beside its root
        assert path_mm[:, 2].min() > 0.0                                     # never into the casing
        assert np.abs(path_mm[-1] - path_mm[-5]).max() < 0.5                 # and lies still
    finally:
        u.close()
