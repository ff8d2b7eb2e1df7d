"""The uprooting planner: costs (eq. 4-7), the rollout environment, workers, waypoints, and a
reduced version of the paper's AB test (Fig. 7)."""

from __future__ import annotations

import math
import os
import signal

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mushroom_harvest.config import Config
from mushroom_harvest.planning.uproot import (
    QUANTITY_NAMES,
    Q,
    UprootSim,
    WorkerError,
    WorkerPool,
    initial_plan,
    picking_cost,
    start_grip_N,
)
from mushroom_harvest.planning.waypoints import extract_waypoints, max_deviation
from mushroom_harvest.scene import single_mushroom_scene
from mushroom_harvest.task import CAP, TCP


def _quantities(n: int) -> np.ndarray:
    return np.zeros((n, len(QUANTITY_NAMES)))


def test_cost_terms_follow_eq4_to_7() -> None:
    cfg = Config()
    goal = np.array([0.0, 0.0, 0.1])
    q = _quantities(4)
    q[:, TCP] = [0.0, 0.0, 0.05]
    q[:, CAP] = [0.0, 0.01, 0.05]          # 1 cm beside the TCP
    q[:, Q["grip_N"]] = [2.0, 2.99, 3.01, 5.0]
    q[:, Q["attached"]] = [1, 1, 0, 0]
    q[:, Q["von_mises_Pa"]] = [1000.0, 9000.0, 0.0, 0.0]
    terms = picking_cost(q, goal, cfg, yield_stress_Pa=8000.0)
    dist = cfg.cost.w_dist * 0.01 + cfg.cost.w_goal * math.hypot(0.01, 0.05)
    np.testing.assert_allclose(terms.dist, dist)
    # eq. 6 as the text reads it: nothing inside the safe limit, w_f * F outside it
    np.testing.assert_allclose(terms.force, [0.0, 0.0, cfg.cost.w_force * 3.01, cfg.cost.w_force * 5.0])
    # eq. 7, held at S_y once detached (and capped there while attached)
    np.testing.assert_allclose(terms.stress, -cfg.cost.w_stress * np.array([1000.0, 8000.0, 8000.0, 8000.0]))
    np.testing.assert_allclose(terms.total, terms.dist + terms.force + terms.stress + terms.neighbour)
    # eq. 6 as printed (force inside the limit) can be added; it is off by default
    gentle = cfg.replace(cost={"w_grip": 0.1})
    np.testing.assert_allclose(picking_cost(q, goal, gentle, 8000.0).force[:2], [0.2, 0.299])
    # a command above f_safe counts even where the master's cap feels less (slipping half out)
    q2 = q.copy()
    q2[:, Q["grip_N"]] = 1.5
    q2[:, Q["grip_cmd_N"]] = [2.0, 3.2, 2.9, 4.0]
    np.testing.assert_allclose(picking_cost(q2, goal, cfg, 8000.0).force, [0.0, cfg.cost.w_force * 3.2, 0.0,
                                                                           cfg.cost.w_force * 4.0])
    assert not picking_cost(q2, goal, cfg.replace(cost={"force_measure": "contact"}), 8000.0).force.any()
    # each term can be switched off from the configuration
    off = cfg.replace(cost={"w_force": 0.0, "w_stress": 0.0})
    t2 = picking_cost(q, goal, off, 8000.0)
    assert not t2.force.any() and not t2.stress.any()


def test_neighbour_term_weighs_their_root_stress_and_tear_outs() -> None:
    cfg = Config().replace(cost={"w_neighbour": 1.0, "w_neighbour_detach": 5.0})
    q = _quantities(3)
    q[:, Q["neighbour_vm_Pa"]] = [0.0, 4000.0, 4000.0]
    q[:, Q["neighbours_detached"]] = [0, 0, 1]
    terms = picking_cost(q, np.zeros(3), cfg, yield_stress_Pa=8000.0)
    np.testing.assert_allclose(terms.neighbour, [0.0, 0.5 * cfg.cost.w_neighbour,
                                                 0.5 * cfg.cost.w_neighbour + cfg.cost.w_neighbour_detach])
    # by default only a tear-out costs (the stress share is off); the paper's cost at w = 0
    assert Config().cost.w_neighbour_detach > 0.0
    np.testing.assert_allclose(picking_cost(q, np.zeros(3), Config(), 8000.0).neighbour,
                               [0.0, 0.0, Config().cost.w_neighbour_detach])
    paper = Config().replace(cost={"w_neighbour_detach": 0.0})
    assert not picking_cost(q, np.zeros(3), paper, 8000.0).neighbour.any()


def test_pushing_the_target_into_a_neighbour_loads_the_neighbours_root() -> None:
    """The quantity behind C_neigh comes from the engine: a neighbour pressed by the target's cap
    feels root stress, one pulled away from does not."""
    from dataclasses import replace

    from mushroom_harvest.scene import Scene, default_mushroom

    a = default_mushroom((0.0, 0.0, 0.0))
    b = replace(default_mushroom((a.cap_diameter + 0.001, 0.0, 0.0)), id=1)
    scene = Scene(bed=single_mushroom_scene().bed, mushrooms=(a, b))
    peaks = {}
    for direction in (1.0, -1.0):
        sim = UprootSim(scene, 0, Config())
        try:
            sim.close_on_cap(2.0, settle_s=0.2)
            act = np.array([0.05 * direction, 0, 0, 0, 0, 0, 2.0 / 3.0])
            qs = np.array([sim.apply(act) for _ in range(15)])
            peaks[direction] = qs[:, Q["neighbour_vm_Pa"]].max()
        finally:
            sim.close()
    assert peaks[1.0] > 500.0 and peaks[1.0] > 5 * peaks[-1.0]


def test_twist_is_bounded_in_speed_and_acceleration() -> None:
    cfg = Config().replace(mushroom={"cap_lateral_friction": 1.0})
    u = UprootSim(single_mushroom_scene(), 0, cfg)
    try:
        u.close_on_cap()
        z0 = u.gripper.target.position[2]
        action = np.zeros(7)
        action[2], action[6] = 5.0, 2.0 / 3.0  # ask for 5 m/s up
        dz = []
        for _ in range(15):
            before = u.gripper.target.position[2]
            u.apply(action)
            dz.append(u.gripper.target.position[2] - before)
        speeds = np.array(dz) / cfg.sim.control_dt_s
        accel_step = cfg.mppi.max_linear_accel_m_s2 * cfg.sim.control_dt_s
        assert np.all(np.abs(np.diff(np.r_[0.0, speeds])) <= accel_step + 1e-9)  # acceleration bound
        assert speeds[0] == pytest.approx(accel_step)  # it did accelerate at the bound ...
        assert speeds.max() == pytest.approx(cfg.mppi.max_linear_speed_m_s)  # ... up to the speed bound
        assert u.gripper.target.position[2] - z0 == pytest.approx(0.5 * accel_step * 10 * 0.01 * 11 + 0.1 * 0.05)
    finally:
        u.close()


def test_workers_reproduce_in_process_rollouts_through_a_detachment() -> None:
    cfg = Config().replace(mushroom={"cap_lateral_friction": 1.0})
    scene = single_mushroom_scene()
    master = UprootSim(scene, 0, cfg)
    master.close_on_cap()
    pool = WorkerPool(scene, 0, cfg, workers=2)
    try:
        rng = np.random.default_rng(0)
        attached = []
        for _ in range(6):
            attached.append(master.mushroom.attached)
            actions = np.zeros((4, 10, 7))
            actions[..., 6] = 2.0 / 3.0
            actions[..., 2] = 0.06 + rng.normal(0, 0.02, (4, 10))
            q_pool, _ = pool.run(actions)
            q_here = master.rollouts(actions)
            assert np.array_equal(q_pool, q_here)
            for k in range(4):  # the master moves on; the workers must follow
                q = master.apply(actions[0, k])
                pool.record(actions[0, k], q)
        assert attached[0] and not attached[-1], f"the test should cross a detachment: {attached}"
    finally:
        pool.close()
        master.close()


@pytest.mark.parametrize("engine", ["pybullet", "mujoco"])
@pytest.mark.parametrize(("mu", "twist"), [(1.0, (0.0, 0.0, 0.06, 0.0, 0.0, 0.0)),     # a pull
                                           # a bend: 0.9 rad/s about the root, v = w x (TCP - root)
                                           (0.3, (0.032, 0.0, 0.005, 0.0, 0.9, 0.0))])
def test_coarse_rollouts_track_the_master(mu: float, twist: tuple[float, ...], engine: str) -> None:
    """The samples step at mppi.rollout_physics_dt_s (PyBullet: 2 ms; MuJoCo: mujoco.rollout_physics_dt_s,
    5 ms), the master at 1 ms: the same actions
    must give the same maneuver (failure within one control step, stresses within 10% of S_y,
    the cap within 0.5 mm), and a rollout must leave the master's own stepping untouched."""
    cfg = Config().replace(mushroom={"cap_lateral_friction": mu})
    assert cfg.mppi.rollout_physics_dt_s == 2 * cfg.sim.physics_dt_s
    assert cfg.mujoco.rollout_physics_dt_s == 5 * cfg.sim.physics_dt_s
    action = np.r_[twist, 2.4 / cfg.gripper.f_safe_N]
    actions = np.tile(action, (1, 30, 1))
    from mushroom_harvest.planning.planner import make_master

    master, twin = (make_master(engine, single_mushroom_scene(), 0, cfg, 1) for _ in range(2))
    try:
        for u in (master, twin):
            u.close_on_cap()
        coarse = master.rollouts(actions)[0]
        fine = np.array([master.apply(a) for a in actions[0]])
        np.testing.assert_array_equal(fine, [twin.apply(a) for a in actions[0]])  # no trace of the rollout
        assert not np.array_equal(coarse, fine)   # the rollout did step coarsely
        s_y = cfg.mushroom.yield_stress_Pa
        fail_fine, fail_coarse = (int(np.argmax(q[:, Q["attached"]] < 0.5)) for q in (fine, coarse))
        assert not fine[-1, Q["attached"]] and not coarse[-1, Q["attached"]]
        assert abs(fail_fine - fail_coarse) <= 1
        # while both are attached, short of the step that crosses S_y (where the stress climbs
        # ~S_y / 2 per control step, so a physics step of timing is ~10% of S_y)
        before = slice(0, min(fail_fine, fail_coarse) - 1)
        for name in ("von_mises_Pa", "axial_Pa", "bending_Pa"):
            assert np.abs(fine[before, Q[name]] - coarse[before, Q[name]]).max() < 0.1 * s_y, name
        assert np.abs(fine[:, CAP] - coarse[:, CAP]).max() < 5e-4
    finally:
        master.close()
        twin.close()


def test_a_dead_worker_is_reported_not_waited_on() -> None:
    cfg = Config()
    pool = WorkerPool(single_mushroom_scene(), 0, cfg, workers=2, timeout_s=30)
    try:
        actions = np.zeros((2, 3, 7))
        actions[..., 6] = 2.0 / 3.0
        pool.run(actions)
        os.kill(pool.procs[1].pid, signal.SIGKILL)
        with pytest.raises(WorkerError, match="worker 1 died"):
            pool.run(actions)
    finally:
        pool.close()


def _path(n: int = 101) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.linspace(0.0, 1.0, n)
    pos = np.c_[0.02 * np.sin(np.pi * t), np.zeros(n), 0.05 * t]           # an arc, then ...
    rot = Rotation.from_rotvec(np.c_[np.radians(30) * np.minimum(t * 2, 1), np.zeros(n), np.zeros(n)])
    return t, pos, rot.as_quat()


def test_waypoints_keep_the_path_within_2mm_and_2deg() -> None:
    t, pos, quats = _path()
    wps = extract_waypoints(t, pos, quats, keep={0: "contact", 40: "detach"})
    dp, da = max_deviation(t, pos, quats, wps)
    assert dp <= 2.0 and da <= 2.0
    assert wps[0].label == "contact" and "detach" in [w.label for w in wps]
    assert len(wps) < 15  # few: a path of 101 poses needs only a handful
    # a straight line at constant orientation needs nothing between its ends
    line = extract_waypoints(t, np.c_[t, t, t] * 0.01, np.tile([0, 0, 0, 1.0], (len(t), 1)), keep={})
    assert len(line) == 2


def test_a_cap_wider_than_the_gripper_is_refused() -> None:
    from mushroom_harvest.config import ConfigError

    with pytest.raises(ConfigError, match="does not fit the gripper"):
        UprootSim(single_mushroom_scene(cap_diameter=0.075, cap_height=0.03, stem_diameter=0.02), 0, Config())


def test_initial_plan_holds_still_at_the_start_grip() -> None:
    cfg = Config()
    plan = initial_plan(cfg, 1.5)
    assert plan.shape == (cfg.mppi.horizon, 7)
    assert not plan[:, :6].any() and np.allclose(plan[:, 6] * cfg.gripper.f_safe_N, 1.5)


def test_start_grip_holds_the_weight_whatever_the_friction() -> None:
    """F0 = s m g / mu_0 from the mushroom's mass, the same for case A and B; capped at f_safe;
    a configured initial_grip_N overrides it; the master really closes with it."""
    from mushroom_harvest.planning.commands import sized_mushroom

    g = Config().sim.gravity_m_s2
    for d in (0.038, 0.052):
        spec = sized_mushroom(d).mushrooms[0]
        grips = []
        for mu in (1.0, 0.3):
            cfg = Config().replace(mushroom={"cap_lateral_friction": mu})
            mass = spec.mass_properties(cfg.mushroom).mass_kg
            grips.append(start_grip_N(spec, cfg))
            assert grips[-1] == pytest.approx(2.0 * mass * g / 0.3)
        assert grips[0] == grips[1]
    assert start_grip_N(sized_mushroom(0.038).mushrooms[0], Config()) < 1.0 < 2.0 < \
        start_grip_N(sized_mushroom(0.052).mushrooms[0], Config())
    big = sized_mushroom(0.065).mushrooms[0]
    assert start_grip_N(big, Config()) == Config().gripper.f_safe_N
    assert start_grip_N(big, Config().replace(mppi={"initial_grip_N": 1.2})) == 1.2
    u = UprootSim(single_mushroom_scene(), 0, Config())
    try:
        u.close_on_cap()
        assert u.gripper.grip_force_N == u.start_grip_N
        assert u.sim.grip_forces(0).sum() == pytest.approx(u.start_grip_N, rel=0.05)
    finally:
        u.close()


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["pybullet", "mujoco"])
@pytest.mark.parametrize("cap_diameter_m", [0.038, 0.052])
def test_reduced_ab_test_pull_at_high_friction_bend_at_low(cap_diameter_m: float, engine: str) -> None:
    """Paper Fig. 7, reduced: stopped 20 ms after the root fails (0.05-0.15 s into the
    maneuver), at the paper's 60 samples, seed 0 for both cases: the same planner, costs and
    start; only the cap friction differs. A small and a large harvest size (38 and 52 mm); the
    small one is where a fixed 2 N start grip made case B half a pull."""
    from mushroom_harvest.planning.commands import sized_mushroom
    from mushroom_harvest.planning.planner import plan_uprooting

    results = {}
    for case, mu in (("A", 1.0), ("B", 0.3)):
        cfg = Config().replace(mushroom={"cap_lateral_friction": mu})
        results[case] = plan_uprooting(sized_mushroom(cap_diameter_m), 0, cfg, seed=0, workers=2,
                                       stop_after_detach_s=0.02, engine=engine)
    a, b = results["A"], results["B"]
    assert a.engine == b.engine == engine
    limit = 1.05 * Config().gripper.f_safe_N
    assert a.detached and b.detached
    assert a.motion == "pull", a.stress_at_detach
    assert b.motion == "bend", b.stress_at_detach
    assert a.peak_grip_force_N <= limit and b.peak_grip_force_N <= limit
    assert b.tilt_at_detach_deg > a.tilt_at_detach_deg
    for r in (a, b):  # the detach waypoint is the first logged pose after the failure
        det = next(w for w in r.waypoints if w.label == "detach")
        assert 0.0 <= det.t - r.detach_time_s < Config().sim.control_dt_s


def test_every_cost_term_is_declared_once_with_its_weights() -> None:
    """The total is the sum of the declared terms, each term's weights are configuration keys,
    and every weight in ``cost:`` belongs to exactly one term."""
    from dataclasses import fields

    from mushroom_harvest.config import CostConfig
    from mushroom_harvest.task import COST_TERMS

    weights = [w for term in COST_TERMS for w in term.weights]
    assert len(weights) == len(set(weights))
    assert set(weights) == {f.name for f in fields(CostConfig) if f.name.startswith("w_")}
    q = _quantities(3)
    q[:, Q["grip_N"]] = [1.0, 4.0, 5.0]
    q[:, Q["neighbours_detached"]] = [0, 1, 2]
    terms = picking_cost(q, np.array([0.0, 0.0, 0.1]), Config(), 8000.0)
    assert set(terms.values) == {t.name for t in COST_TERMS}
    np.testing.assert_allclose(terms.total, sum(terms.values.values()))
    for term in COST_TERMS:   # switching a term's weights off zeroes it
        off = Config().replace(cost=dict.fromkeys(term.weights, 0.0))
        assert not picking_cost(q, np.array([0.0, 0.0, 0.1]), off, 8000.0).values[term.name].any(), term.name
