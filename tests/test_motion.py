"""Issue 7: the "real world" Panda, IK and RRT-Connect, trajectory timing and Real2Sim."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mushroom_harvest.config import Config
from mushroom_harvest.hand import tcp_of, top_down
from mushroom_harvest.motion.pick import blend, interpolate_waypoints, polyline_distance
from mushroom_harvest.motion.rrt import check_segment, plan_joint_path, seed_ompl
from mushroom_harvest.motion.trajectory import (
    SAMPLE_DT_S,
    Fractions,
    check_limits,
    spline_timing,
    time_joint_path,
)
from mushroom_harvest.panda import LIMITS, PARK_Q
from mushroom_harvest.planning.waypoints import Waypoint
from mushroom_harvest.real2sim import hand_yaw, orientation_with_yaw, spec_from_detection
from mushroom_harvest.robot.world import RealWorld, perturb_materials
from mushroom_harvest.scene import Bed, MushroomSpec, generate_bed, single_mushroom_scene
from mushroom_harvest.sim.arm import ArmModel, UnreachableError, angle_deg

CFG = Config()
BASE_XYZ = (CFG.harvest.arm_base_x_m, CFG.harvest.arm_base_y_m, CFG.harvest.arm_base_z_m)


def _model(obstacles=()) -> ArmModel:
    from mushroom_harvest.sim.bullet import Pose

    return ArmModel(CFG, Pose.of(BASE_XYZ), Bed(), obstacles)


def test_ik_round_trip_and_unreachable_reason() -> None:
    with _model() as model:
        rng = np.random.default_rng(3)
        for _ in range(6):
            tcp = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.12, 0.12), rng.uniform(0.02, 0.15)])
            orn = top_down(tcp, rng.uniform(-1.5, 1.5)).orientation
            q = model.ik(tcp, orn, PARK_Q, restarts=4)
            assert LIMITS.within(q)
            hand = model.fk(q)
            got = tcp_of(hand)
            assert np.linalg.norm(got - tcp) < 5e-4
            assert angle_deg(hand.orientation, orn) < 0.5
        with pytest.raises(UnreachableError, match="reaches"):
            model.ik(np.array([0.6, 0.0, 0.05]), top_down(np.zeros(3)).orientation, PARK_Q)


def test_rrt_connect_goes_around_an_obstacle_the_straight_line_hits() -> None:
    seed_ompl(0)
    # a tall post between two hand poses over the bed
    post = MushroomSpec(id=9, position=(0.08, 0.0, 0.0), orientation=(0, 0, 0, 1), cap_diameter=0.06,
                        cap_height=0.08, stem_diameter=0.02, stem_height=0.1)
    with _model([post]) as model:
        a = model.ik(np.array([0.08, -0.14, 0.12]), top_down(np.zeros(3)).orientation, PARK_Q, restarts=4)
        b = model.ik(np.array([0.08, 0.14, 0.12]), top_down(np.zeros(3)).orientation, a, restarts=4)
        assert check_segment(model, a, b), "the test needs a straight line through the post"
        path = plan_joint_path(model, a, b, 5.0)
        assert np.allclose(path[0], a) and np.allclose(path[-1], b)
        for qa, qb in itertools.pairwise(path):
            assert not check_segment(model, qa, qb, step_rad=0.01)


def test_joint_timing_is_jerk_limited_time_optimal_and_at_rest_at_the_ends() -> None:
    """Each straight joint-space piece: within the configured fractions of all four limits by finite
    differences of its 1 kHz samples; straight in joint space; at rest (qd = qdd = 0) at both ends;
    no faster than a rest-to-rest trapezoid allows (velocity and acceleration alone) and, being
    time-optimal, no slower than that trapezoid plus one jerk ramp per corner of the profile."""
    frac = Fractions(0.8, 0.5, 0.5)
    dq = np.array([1.0, -0.5, 0.3, 0.4, -0.8, 0.2, 1.2])
    path = np.stack([PARK_Q, PARK_Q + dq, PARK_Q])
    t, q, qd, qdd = time_joint_path(path, frac)
    assert np.allclose(np.diff(t), SAMPLE_DT_S)
    assert np.allclose(q[-1], path[-1]) and np.abs(qd[[0, -1]]).max() < 1e-9 and np.abs(qdd[[0, -1]]).max() < 1e-9
    assert check_limits(t, q, frac) == []
    assert check_limits(t, q, Fractions(0.7, 0.5, 0.5)) != []     # it does use the velocity it may
    half = len(t) // 2
    s = (q[:half] - PARK_Q) / dq                                     # one scalar along the line
    assert np.allclose(s, s[:, :1], atol=1e-9)
    # the slowest joint's trapezoid bounds one piece from below, plus a jerk ramp per corner from above
    lower = max(trapezoid(float(d), float(v), float(a)) for d, v, a in zip(np.abs(dq), frac.v, frac.a, strict=True))
    ramps = float(np.max(4 * frac.a / frac.j))
    assert lower <= t[-1] / 2 <= lower + ramps + 2 * SAMPLE_DT_S
    assert np.allclose(np.gradient(q, t, axis=0), qd, atol=0.02)   # the velocities are the positions'


def trapezoid(distance: float, v_max: float, a_max: float) -> float:
    """Rest-to-rest time under a speed and an acceleration limit (no jerk limit)."""
    if distance >= v_max * v_max / a_max:
        return distance / v_max + v_max / a_max
    return 2.0 * np.sqrt(distance / a_max)


def test_the_uproot_keeps_its_timing_unless_the_arm_cannot_follow() -> None:
    """A slow path keeps its times (stretch 1); one too fast for the arm is stretched until every limit
    holds, and no further than the worst limit asks (velocity k, acceleration k^2, jerk k^3)."""
    t = np.linspace(0.0, 1.0, 101)
    slow = PARK_Q + np.outer(0.5 * (1 - np.cos(np.pi * t)), np.full(7, 0.2))
    ts, qs, _, _, k = spline_timing(t, slow, Fractions())
    assert k == pytest.approx(1.0, abs=2e-3) and check_limits(ts, qs) == []
    tf = np.linspace(0.0, 0.1, 11)
    fast = PARK_Q + np.outer(0.5 * (1 - np.cos(np.pi * tf / 0.1)), np.full(7, 0.5))
    ts, qs, qds, _, k = spline_timing(tf, fast, Fractions())
    assert k > 1.5 and check_limits(ts, qs) == []
    assert np.allclose(qs[[0, -1]], fast[[0, -1]]) and np.abs(qds[[0, -1]]).max() < 1e-9
    assert check_limits(ts * 0.97, qs) != []                        # as slow as needed, no slower


def test_blend_bounds_acceleration_and_stays_close_to_the_corners() -> None:
    wps = [Waypoint(0.0, (0, 0, 0), (0, 0, 0, 1), "contact"), Waypoint(0.1, (0.0, 0.01, 0.0), (0, 0, 0, 1), "a"),
           Waypoint(0.5, (0.0, 0.01, 0.04), (0, 0, 0, 1), "end")]
    dt = 0.01
    pos, quat = interpolate_waypoints(wps, np.arange(0.0, 0.5 + 1e-9, dt))
    out, _, _ = blend(pos, quat, dt, 1.0, 10.0)
    v = np.diff(out, axis=0) / dt
    acc = np.linalg.norm(np.diff(v, axis=0), axis=1) / dt
    assert acc.max() <= 1.0 + 1e-6
    assert np.allclose(out[0], pos[0]) and np.allclose(out[-1], pos[-1])     # at rest at both ends
    assert np.linalg.norm(v[0]) < 1e-9 and np.linalg.norm(v[-1]) < 1e-9
    offset = polyline_distance(out, np.array([w.position for w in wps])).max()
    assert 0.0 < offset < 2e-3   # rounds the corner, within the waypoint tolerance


def test_orientation_with_yaw_keeps_axis_and_yaw() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis = np.array([rng.normal(0, 0.1), rng.normal(0, 0.1), 1.0])
        axis /= np.linalg.norm(axis)
        yaw = rng.uniform(-3.0, 3.0)
        qt = orientation_with_yaw(axis, yaw)
        assert np.allclose(Rotation.from_quat(qt).apply([0, 0, 1]), axis, atol=1e-9)
        assert Rotation.from_quat(qt).as_euler("xyz")[2] == pytest.approx(yaw, abs=1e-9)
    assert hand_yaw(top_down(np.zeros(3), 0.7).orientation) == pytest.approx(0.7)


def test_real2sim_spec_reproduces_a_true_mushroom_from_its_visible_shape() -> None:
    true = generate_bed(3, 2).mushrooms[1]
    spec = spec_from_detection(0, true.apex, true.axis, true.cap_diameter, true.cap_height, 0.0)
    assert np.allclose(spec.apex, true.apex, atol=1e-9)
    assert spec.stem_height == pytest.approx(true.stem_height, abs=1e-3)   # from the casing plane
    assert 0.010 <= spec.stem_diameter <= 0.020


def test_true_parameters_are_drawn_within_the_spreads_and_seeded() -> None:
    scene = generate_bed(6, 1)
    a, b, c = perturb_materials(scene, CFG, 0), perturb_materials(scene, CFG, 0), perturb_materials(scene, CFG, 1)
    m, h = CFG.mushroom, CFG.harvest
    e = np.array([s.material["young_modulus_Pa"] for s in a.mushrooms]) / m.young_modulus_Pa
    y = np.array([s.material["yield_stress_Pa"] for s in a.mushrooms]) / m.yield_stress_Pa
    mu = np.array([s.material["cap_lateral_friction"] for s in a.mushrooms]) - m.cap_lateral_friction
    assert (np.abs(e - 1) <= h.world_stiffness_spread).all() and (np.abs(y - 1) <= h.world_yield_spread).all()
    assert (np.abs(mu) <= h.world_friction_spread + 1e-12).all() and np.std(e) > 0.01
    assert a == b and a != c


def test_arm_tracks_a_timed_trajectory_with_the_hand_on_its_flange() -> None:
    scene = single_mushroom_scene()
    with RealWorld(scene, CFG) as world, _model(scene.mushrooms) as model:
        goal_tcp = scene.mushrooms[0].apex + np.array([0.0, 0.0, 0.08])
        q_goal = model.ik(goal_tcp, top_down(goal_tcp).orientation, PARK_Q, restarts=4)
        path = plan_joint_path(model, world.arm.q(), q_goal, 3.0)
        t, q, qd, _ = time_joint_path(path, Fractions(0.5, 0.3, 0.3))
        world.run(t, q, qd, None)
        world.settle(0.2)
        assert np.linalg.norm(world.gripper.tcp() - goal_tcp) < 1e-3
        with world.judging():
            assert world.attached(0)


def test_the_arm_scans_from_the_drop_off_and_parks_only_where_it_hides_the_bed() -> None:
    """By its own model: at the drop-off beside the bed and parked over its base, the arm is in no scan
    view's way; with the hand over the bed it is in every one; a ball between a camera and the tray
    hides the tray from that camera only."""
    from mushroom_harvest.perception.scan import arc_poses, hides_bed
    from mushroom_harvest.pipeline import ARM_RADIUS_M

    bed = Bed()
    poses = arc_poses(CFG.perception.scan, bed)
    h = CFG.harvest
    with _model() as model:
        drop = np.array([h.drop_x_m, h.drop_y_m, h.drop_z_m])
        q_drop = model.ik(drop, top_down(drop).orientation, PARK_Q, restarts=4)
        over = np.array([0.0, 0.0, 0.1])
        q_over = model.ik(over, top_down(over).orientation, PARK_Q, restarts=4)
        assert hides_bed(model.body_points(q_drop), ARM_RADIUS_M, poses, bed) == []
        assert hides_bed(model.body_points(PARK_Q), ARM_RADIUS_M, poses, bed) == []
        assert hides_bed(model.body_points(q_over), ARM_RADIUS_M, poses, bed) == list(range(len(poses)))
    camera = poses[0][:3, 3]
    between = 0.5 * camera + 0.5 * np.array([0.0, 0.0, 0.0])
    assert hides_bed(between[None], 0.01, poses, bed) == [0]


def test_a_straight_line_of_no_length_is_a_rest_not_an_error() -> None:
    """A lift that already starts at its height: two samples at rest, within every limit."""
    from mushroom_harvest.motion.trajectory import time_dense_path

    qs = np.stack([PARK_Q, PARK_Q + 1e-10, PARK_Q + 2e-10])
    t, q, qd, _ = time_dense_path(qs, 1e-7, 0.4, 5.0, Fractions())
    assert len(t) == 2 and np.allclose(q[-1], qs[-1]) and not qd.any() and check_limits(t, q) == []


def test_the_uproot_holds_a_freed_cap_with_the_carry_grip_once_the_hand_has_risen() -> None:
    """The plan's squeeze stands until the hand is ``freed_rise_m`` above its grasp; from there on
    (even where the plan lowers the hand again) it is at least the carry grip."""
    from mushroom_harvest.motion.pick import freed_grip_N, freed_rise_m
    from mushroom_harvest.pipeline import planning_config

    limit = freed_rise_m(planning_config(CFG))
    assert limit == pytest.approx(2.0 * 1.5 * 8e3 * 0.015 / 1e5)   # 2 S_y L / E of the planned root
    grip = np.array([2.4, 2.6, 1.0, 1.2, 0.8, 0.6, 2.5])
    rise = np.array([0.0, 0.001, 0.002, limit, 0.02, 0.0005, 0.03])
    floored = freed_grip_N(grip, rise, limit, CFG)
    carry = CFG.harvest.carry_grip_N
    np.testing.assert_allclose(floored, [2.4, 2.6, 1.0, carry, carry, carry, 2.5])
    np.testing.assert_allclose(freed_grip_N(grip, rise, np.inf, CFG), grip)


def test_the_arm_leaves_the_plan_for_the_lift_soon_after_its_masters_root_failed() -> None:
    from mushroom_harvest.motion.pick import UprootPlan, uproot_end_s

    plan = UprootPlan(waypoints=[], grip_t_s=np.zeros(1), grip_N=np.zeros(1), opening_m=0.06, initial_grip_N=2.0,
                      duration_s=1.5, detach_t_s=0.32)
    assert uproot_end_s(plan, CFG) == pytest.approx(0.32 + CFG.harvest.after_failure_s)
    assert uproot_end_s(plan, CFG.replace(harvest={"after_failure_s": 5.0})) == 1.5
    assert uproot_end_s(UprootPlan([], np.zeros(1), np.zeros(1), 0.06, 2.0, 1.5), CFG) == 1.5


def test_an_arm_left_down_on_the_casing_escapes_straight_up_and_parks() -> None:
    """A closed loop can stop with the hand down among the caps, a fingertip on the perceived
    casing: no path may start in collision, so the park is refused; the escape lifts straight up
    out of what the hand touches and parks, within the Panda's limits. What it did not touch at
    its start still counts: a cap over the hand's way up refuses it."""
    from mushroom_harvest.motion.pick import escape_segments, free_move

    target = MushroomSpec(id=0, position=(0.0, 0.0, 0.0), orientation=(0, 0, 0, 1), cap_diameter=0.04,
                          cap_height=0.02, stem_diameter=0.014, stem_height=0.02)
    tcp = np.array([0.0, 0.0, 0.008])   # the finger tips (9 mm under the TCP) 1 mm into the casing
    orn = top_down(tcp, 0.0).orientation
    with _model([target]) as model:
        q = model.ik(tcp, orn, PARK_Q, restarts=4)
        model.ignored = {0}
        assert "hand-casing" in model.collisions(q, 0.06, 0.0)
        with pytest.raises(UnreachableError, match="collision"):
            free_move(model, q, PARK_Q, CFG, "park", CFG.gripper.max_opening_m)
        up, park = escape_segments(model, q, tcp, orn, target, CFG)
        top = tcp_of(model.fk(up.q[-1]))
        assert top[2] >= model.bed.casing_height + CFG.harvest.lift_clear_m - 1e-4
        assert np.linalg.norm(top[:2] - tcp[:2]) < 5e-4          # straight up
        assert np.abs(park.q[-1] - PARK_Q).max() < 1e-6 and park.open_to_m == CFG.gripper.max_opening_m
        for seg in (up, park):
            assert check_limits(seg.t, seg.q, Fractions()) == []
    # something over the hand's way up, not touched at the start (a mushroom's cylinder 12 cm up)
    over = MushroomSpec(id=1, position=(0.0, 0.05, 0.12), orientation=(0, 0, 0, 1), cap_diameter=0.04,
                        cap_height=0.02, stem_diameter=0.014, stem_height=0.03)
    with _model([target, over]) as model:
        q = model.ik(tcp, orn, PARK_Q, restarts=4)
        model.ignored = {0}
        assert "hand-mushroom 1" not in model.collisions(q, None, 0.0)
        with pytest.raises(UnreachableError, match="the escape would hit hand-mushroom 1"):
            escape_segments(model, q, tcp, orn, target, CFG, [over])
