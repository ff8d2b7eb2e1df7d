"""Issue 20: the loop acts on what the robot senses; ground truth is the judge's alone; the world
draws its truth apart from what the planner assumes; bruises from every physics step."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mushroom_harvest.config import Config
from mushroom_harvest.robot.world import RealWorld, TruthLockedError, perturb_materials
from mushroom_harvest.scene import Bed, generate_bed, single_mushroom_scene

CFG = Config()


def test_the_world_draws_its_own_spread_and_keeps_a_bed_files_values() -> None:
    """World spreads twice the assumed ones reach beyond the assumed bounds (and stay within their
    own); the planner's worst cases still come from the assumed spread; a value the bed gives is
    the truth, and giving it does not change the other mushrooms' draws."""
    from mushroom_harvest.pipeline import planning_config

    wide = CFG.replace(harvest={"world_stiffness_spread": 0.4, "world_yield_spread": 0.4,
                                "world_friction_spread": 0.1})
    bed = generate_bed(8, 2)
    m, h = CFG.mushroom, CFG.harvest
    draws = [perturb_materials(bed, wide, seed).mushrooms for seed in range(10)]
    e = np.array([s.material["young_modulus_Pa"] / m.young_modulus_Pa for d in draws for s in d])
    y = np.array([s.material["yield_stress_Pa"] / m.yield_stress_Pa for d in draws for s in d])
    mu = np.array([s.material["cap_lateral_friction"] - m.cap_lateral_friction for d in draws for s in d])
    assert np.abs(e - 1).max() <= 0.4 and np.abs(e - 1).max() > h.stiffness_spread
    assert np.abs(y - 1).max() <= 0.4 and np.abs(y - 1).max() > h.yield_spread
    assert np.abs(mu).max() <= 0.1 + 1e-12 and np.abs(mu).max() > h.friction_spread
    assert planning_config(wide).mushroom == planning_config(CFG).mushroom
    strong = replace(bed.mushrooms[3], material={"yield_stress_Pa": 2.0 * m.yield_stress_Pa})
    given = replace(bed, mushrooms=(*bed.mushrooms[:3], strong, *bed.mushrooms[4:]))
    a, b = perturb_materials(bed, wide, 5), perturb_materials(given, wide, 5)
    assert b.mushrooms[3].material["yield_stress_Pa"] == 2.0 * m.yield_stress_Pa
    assert b.mushrooms[3].material["young_modulus_Pa"] == a.mushrooms[3].material["young_modulus_Pa"]
    assert [s.material for i, s in enumerate(b.mushrooms) if i != 3] == \
        [s.material for i, s in enumerate(a.mushrooms) if i != 3]


def test_ground_truth_is_locked_outside_the_judge() -> None:
    with RealWorld(single_mushroom_scene(), CFG) as world:
        reads = [lambda: world.attached(0), lambda: world.in_bin(0), lambda: world.apex_shift_mm(0),
                 world.apexes, lambda: world.failure(0), world.take_record,
                 lambda: world.truth_of(np.zeros(3), 0.03)]
        for read in reads:
            with pytest.raises(TruthLockedError, match="judge"):
                read()
        with world.judging():
            assert world.attached(0) and not world.in_bin(0) and world.failure(0) is None
        with pytest.raises(TruthLockedError):
            world.attached(0)
        s = world.sense()   # the robot's own sensors are always there
        assert s.q_rad.shape == (7,) and s.tau_Nm.shape == (7,) and s.width_m > 0.05
        assert np.abs(s.flange_force_N).max() < 0.05          # the hand at rest carries nothing


def test_fingertip_sensors_and_the_judges_force_record_against_the_command() -> None:
    """Fingers closed on a cap with a total squeeze F: at rest the two fingertip sensors sum to F
    (Newton's third law on the cap) and the hand holds; the judge's per-step record peaks at or above
    F and counts the time above f_safe exactly when F exceeds it."""
    from mushroom_harvest.pipeline import holds

    scene = single_mushroom_scene()
    spec = scene.mushrooms[0]
    f_safe = CFG.gripper.f_safe_N
    with RealWorld(scene, CFG) as world:
        _hand_round_the_cap(world, spec)
        assert not holds(world.sense().to_dict())             # open: nothing touches the pads
        with world.judging():
            world.take_record()
        for force, hold_s in ((0.8 * f_safe, 0.4), (1.3 * f_safe, 0.5)):
            world.gripper.close(force)
            world.settle(hold_s)
            s = world.sense()
            with world.judging():
                record = world.take_record()
            assert s.finger_force_N.sum() == pytest.approx(force, rel=0.03)
            assert holds(s.to_dict()) and abs(s.width_m - spec.cap_diameter) < 0.004   # on the cap
            assert record.peak_grip_N[0] >= 0.98 * force
            if force < f_safe:
                assert record.over_f_safe_s.get(0, 0.0) < 0.02     # at most the closing impact
            else:
                assert record.over_f_safe_s[0] == pytest.approx(hold_s, abs=0.01)


def _hand_round_the_cap(world: RealWorld, spec: object, miss_m: float = 0.0) -> np.ndarray:
    """Put the arm's open hand round ``spec``'s cap at its grip point, as the descent leaves it,
    ``miss_m`` off it along the hand's closing axis (towards the finger on its + side); returns the
    arm's configuration."""
    from scipy.spatial.transform import Rotation

    from mushroom_harvest.hand import top_down
    from mushroom_harvest.panda import PARK_Q
    from mushroom_harvest.sim.arm import ArmModel
    from mushroom_harvest.sim.gripper import FINGERS
    from mushroom_harvest.task import grasp_opening_m, grip_point

    with ArmModel(CFG, world.base, world.scene.bed, ()) as model:
        tcp = grip_point(spec)
        orientation = top_down(tcp).orientation
        q = model.ik(tcp + miss_m * Rotation.from_quat(orientation).as_matrix()[:, 1], orientation, PARK_Q,
                     restarts=4)
    world.arm.reset(q)
    world.q_target = q.copy()
    world.gripper.body.set_pose(world.arm.hand_pose())
    for j in FINGERS:
        world.gripper.body.reset_joint(j, grasp_opening_m(spec) / 2)
    world.gripper.open(grasp_opening_m(spec))
    world.settle(0.2)
    return q


def test_a_compliant_close_centres_the_hand_on_a_cap_the_perceived_centre_missed() -> None:
    """The real world's close can run with the hand compliant across its closing axis
    (``harvest.grasp_centring_m_per_N_s`` = 30; the default, 0, is rigid): a hand 3 mm off the cap's
    centre, either way, moves onto it as the nearer finger touches, and the cap's apex moves under
    0.5 mm; a rigid hand pushes it 2.5 mm or more aside (measured: 4.4-4.8 mm rigid, 0.19-0.20 mm
    compliant). With the hand on the centre it stays within 0.3 mm (0.17 mm either way). No close
    bruises (peaks 2.6-2.8 N against f_safe 3 N). Replayed as commanded (``as_run``) in a fresh
    world, without the compliance, the close brings the cap to the same place to the last bit, as a
    resume needs."""
    from mushroom_harvest.motion.trajectory import Segment
    from mushroom_harvest.robot.executor import ExecutionLog

    scene = single_mushroom_scene()
    spec = scene.mushrooms[0]
    grip = CFG.harvest.plan_force_margin * CFG.gripper.f_safe_N
    compliant = CFG.replace(harvest={"grasp_centring_m_per_N_s": 30.0})

    def close(cfg: Config, miss_m: float, segment: Segment | None = None) -> tuple[float, Segment, np.ndarray]:
        with RealWorld(scene, cfg) as world:
            q = _hand_round_the_cap(world, spec, miss_m)
            seg = segment or Segment("close", np.array([0.0, 1e-3]), np.stack([q] * 2), np.zeros((2, 7)),
                                     grip_N=np.full(2, grip), hold_s=0.45, centre=True)
            world.execute([seg], ExecutionLog())
            with world.judging():
                assert world.take_record().peak_grip_N[0] < CFG.gripper.f_safe_N
                return world.apex_shift_mm(0), world.as_run[0], world.apexes()[0]

    rigid = CFG                                              # the default: 0
    assert rigid.harvest.grasp_centring_m_per_N_s == 0.0
    for miss_m in (0.003, -0.003):
        shift_mm, ran, apex = close(compliant, miss_m)
        assert shift_mm < 0.5
        assert ran.notes["centred_mm"] == pytest.approx(-miss_m * 1e3, abs=0.5)
        assert not ran.centre and len(ran.t) == round(0.451 / CFG.sim.physics_dt_s) + 1
        assert close(rigid, miss_m)[0] > 2.5
    _, replayed, again = close(rigid, miss_m, ran)
    assert np.array_equal(again, apex) and replayed is ran   # nothing to shift: run as it is
    shift_mm, ran, _ = close(compliant, 0.0)
    assert shift_mm < 0.3 and abs(ran.notes["centred_mm"]) < 0.3


def test_the_hand_closes_on_a_cap_slowly_enough_that_the_impact_does_not_bruise_it() -> None:
    """The arm's hand closes at ``harvest.grasp_speed_m_s`` (0.02 m/s, the robot adapter's grasp
    speed): with a start grip at the loop's margin (0.85 f_safe) the squeeze's peak as the fingers
    hit the cap stays under f_safe, and the impact above the grip is smaller than at the fingers'
    opening speed (0.05 m/s): here 0.25 N against 0.35 N, a part of it (m v / dt) growing with the
    speed. Re-executed, the pick of a rough-bed run that bruised a 52 mm cap at the close (3.09 N
    from a 2.27 N start, the arm just down from its descent) peaks at 2.36 N at 0.02 m/s."""
    from mushroom_harvest.motion.pick import CLOSE_AFTER_TOUCH_S, UprootPlan, close_hold_s
    from mushroom_harvest.task import grasp_opening_m

    spec = single_mushroom_scene().mushrooms[0]
    grip = CFG.harvest.plan_force_margin * CFG.gripper.f_safe_N
    over = {}
    for speed in (CFG.harvest.grasp_speed_m_s, CFG.gripper.finger_speed_m_s):
        with RealWorld(single_mushroom_scene(), CFG) as world:
            _hand_round_the_cap(world, spec)
            world.gripper.close_speed_m_s = speed
            with world.judging():
                world.take_record()
            world.gripper.close(grip)
            world.settle(0.4)
            with world.judging():
                over[speed] = world.take_record().peak_grip_N[0] - grip
            assert world.sense().finger_force_N.sum() == pytest.approx(grip, rel=0.03)
    slow, fast = over[CFG.harvest.grasp_speed_m_s], over[CFG.gripper.finger_speed_m_s]
    assert grip + slow < CFG.gripper.f_safe_N
    assert slow < 0.8 * fast
    # the close waits for the slower fingers to reach the cap and settle
    plan = UprootPlan(waypoints=(), grip_t_s=np.zeros(1), grip_N=np.zeros(1), opening_m=grasp_opening_m(spec),
                      initial_grip_N=grip, duration_s=1.0)
    travel_s = (grasp_opening_m(spec) - spec.cap_diameter) / 2 / CFG.harvest.grasp_speed_m_s
    assert close_hold_s(plan, spec, CFG) == pytest.approx(travel_s + CLOSE_AFTER_TOUCH_S)


def test_the_casing_comes_from_the_scan_not_the_tray_setting() -> None:
    """A bed whose casing stands 12 mm above the tray's configured height: the scan, aimed by the
    configuration, finds the casing where it is."""
    from mushroom_harvest.perception.camera import SimulatedDepthCamera
    from mushroom_harvest.perception.perceive import perceive
    from mushroom_harvest.sim.world import BedSim

    truth = generate_bed(3, 6)
    truth = replace(truth, bed=Bed(truth.bed.size, 0.012),
                    mushrooms=tuple(replace(s, position=(s.position[0], s.position[1], s.position[2] + 0.012))
                                    for s in truth.mushrooms))
    cell = Bed(truth.bed.size, 0.0)
    with BedSim(truth) as sim:
        camera = SimulatedDepthCamera(sim, CFG.perception, seed=np.random.SeedSequence([0, 0]))
        scan = perceive(camera, cell, CFG.perception, seed=0, views=4)
    assert scan.perceived_bed(cell).casing_height == pytest.approx(0.012, abs=0.0015)
    assert scan.perceived_bed(cell).size == cell.size
    assert len(scan.detections) == 3


class _StrictSim:
    """The real world's simulation as the loop may see it: its clock and stepping, but no mushroom
    state unless the judge has opened the truth."""

    def __init__(self, sim, world) -> None:
        self._sim, self._world = sim, world

    def __getattr__(self, name: str):
        if name in ("mushrooms", "mushroom", "failures", "detach_time_s", "scene") and not self._world._judging:
            raise TruthLockedError(f"the loop read sim.{name} outside the judge")
        return getattr(self._sim, name)


@pytest.mark.slow
def test_the_loop_senses_a_root_that_held_and_retries_it_harder(monkeypatch) -> None:
    """A root far stronger than the planner assumes (the bed file's truth): the plan tears it out in
    the master, not in the real world. Without reading the truth (the world refuses, even through its
    simulation's mushrooms), the robot finds its hand empty after the lift, sees the mushroom still
    standing at the rescan, calls it rooted, and plans the retry against a stronger root."""
    import mushroom_harvest.pipeline as pipeline
    import mushroom_harvest.robot.world as world_module

    class StrictWorld(RealWorld):
        def __init__(self, scene, cfg) -> None:
            super().__init__(scene, cfg)
            self.sim = _StrictSim(self.sim, self)

    monkeypatch.setattr(world_module, "RealWorld", StrictWorld)
    held: list[int] = []
    original = pipeline.planning_config
    monkeypatch.setattr(pipeline, "planning_config", lambda cfg, h=0: held.append(h) or original(cfg, h))
    scene = generate_bed(1, 11, cluster_probability=0.0)
    strong = replace(scene.mushrooms[0], material={"yield_stress_Pa": 1e8})
    cfg = CFG.replace(mppi={"samples": 16, "horizon": 10}, harvest={"max_attempts": 2})
    result = pipeline.harvest(replace(scene, mushrooms=(strong,)), cfg, seed=0, workers=1)
    s = result.summary()
    log = s["pick_log"]
    assert [p["status"] for p in log] == ["not detached", "not detached"], [p["reason"] for p in log]
    assert log[0]["verdict"] == "rooted" and not pipeline.holds(log[0]["sensed"]["after_lift"])
    assert held == [0, 1]                       # the retry planned against a root judged to have held
    assert s["sensing"]["agree"] == s["sensing"]["judged"] >= 1
    assert s["end_reason"] == "only skipped mushrooms left"


def test_closed_loop_needs_the_engine_that_can_resynchronise() -> None:
    from mushroom_harvest.config import ConfigError

    with pytest.raises(ConfigError, match=r"closed-loop.*mujoco"):
        CFG.replace(harvest={"uproot_control": "closed-loop"}, mppi={"engine": "pybullet"})


@pytest.mark.slow
def test_closed_loop_uproot_harvests_and_its_motion_replays(tmp_path) -> None:
    """Closed loop on a single mushroom: MPPI re-plans every control period from the master kept
    in step with the real hand, the cap comes free in the real world and reaches the bin unbruised;
    the pick's executed motion (one segment per control period) replays into a fresh world to the
    same bed, which is what a resume relies on."""
    from mushroom_harvest.pipeline import HarvestLoop, RunRecorder, harvest

    cfg = CFG.replace(harvest={"uproot_control": "closed-loop"})
    scene = generate_bed(1, 11, cluster_probability=0.0)
    s = harvest(scene, cfg, seed=0, out=tmp_path, workers=1).summary()
    pick = s["pick_log"][0]
    assert pick["status"] == "harvested" and pick["verdict"] == "freed and held", pick["reason"]
    loop = pick["closed_loop"]
    # the loop hands the freed cap to the straight lift harvest.after_failure_s after its master's root failed
    assert loop["stop"] == "the root failed: the straight lift takes over" and loop["updates"] >= 10
    dt = CFG.sim.control_dt_s
    assert loop["updates"] * dt == pytest.approx(loop["master_detach_s"] + CFG.harvest.after_failure_s, abs=5 * dt)
    assert loop["max_tcp_error_mm"] < 5.0          # the arm followed the re-planned hand path
    assert loop["master_detach_s"] is not None and pick["real_detach_s"] is not None
    assert not s["mushrooms"][0]["bruised"]
    from test_harvest import assert_runnable

    # jerk-limited too; a re-planned uproot has no waypoints of its own
    doc = assert_runnable(tmp_path / "pick_01" / "trajectory.json", pick["robot_s"], waypoints=False)
    assert [seg["name"] for seg in doc["segments"]].count("uproot") == 1   # its periods as one segment
    with HarvestLoop(scene, cfg, 0, RunRecorder(tmp_path), None, 1, False) as again:
        again.replay()                             # raises if the replayed bed differs from the record
        assert len(again.picks) == 1
