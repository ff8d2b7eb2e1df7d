"""The PyBullet simulation framework against the model's formulas (issue: foundation)."""

from __future__ import annotations

import numpy as np
import pytest

from mushroom_harvest.config import Config
from mushroom_harvest.hand import top_down
from mushroom_harvest.mushroom.geometry import margin_height
from mushroom_harvest.mushroom.model import (
    RootSection,
    pull_failure_force_N,
    root_stiffness,
    root_stress,
    side_failure_force_N,
)
from mushroom_harvest.scene import MushroomSpec, default_mushroom, generate_bed, single_mushroom_scene
from mushroom_harvest.sim.bullet import Pose
from mushroom_harvest.sim.experiments import measure_stiffness, ramp_load
from mushroom_harvest.sim.world import BedSim


def test_a_generated_bed_left_alone_stays_put() -> None:
    with BedSim(generate_bed(10, seed=7)) as sim:
        apex0 = np.array([m.apex() for m in sim.mushrooms])
        np.testing.assert_allclose(apex0, [m.spec.apex for m in sim.mushrooms], atol=1e-6)
        sim.settle(2.0)
        moved_mm = np.linalg.norm(np.array([m.apex() for m in sim.mushrooms]) - apex0, axis=1) * 1e3
        assert all(m.attached for m in sim.mushrooms)
        assert moved_mm.max() < 1.0, moved_mm


@pytest.mark.parametrize("spec", [default_mushroom(),
                                  default_mushroom(cap_diameter=0.052, cap_height=0.024, stem_diameter=0.018,
                                                   stem_height=0.04)], ids=["45mm", "52mm"])
def test_virtual_stiffness_experiments_match_eq1(spec: MushroomSpec) -> None:
    cfg = Config()
    want = root_stiffness(spec.stem_diameter, cfg.mushroom)
    got = measure_stiffness(spec, cfg)
    assert got["pull_N_m"] == pytest.approx(want.pull_N_m, rel=0.05)
    assert got["bend_Nm_rad"] == pytest.approx(want.bend_Nm_rad, rel=0.05)  # anisotropy included
    assert got["rot_Nm_rad"] == pytest.approx(want.rot_Nm_rad, rel=0.05)


def _independent_von_mises(response_q: np.ndarray, spec: MushroomSpec, cfg: Config) -> np.ndarray:
    k = root_stiffness(spec.stem_diameter, cfg.mushroom)
    return root_stress(k.pull_N_m * response_q[:, 0], k.bend_Nm_rad * np.abs(response_q[:, 1]),
                       k.rot_Nm_rad * response_q[:, 2], spec.stem_diameter)[3]


def test_axial_pull_fails_at_sy_times_a_in_the_crossing_control_step() -> None:
    cfg, spec = Config(), default_mushroom()
    f_fail = pull_failure_force_N(spec.stem_diameter, cfg.mushroom)
    r = ramp_load(spec, cfg, "axial", 1.3 * f_fail, duration_s=6.0)
    assert r.detach_index is not None
    assert r.load[r.detach_index] == pytest.approx(f_fail, rel=0.10)
    # the stress computed here from the joint deflection alone crosses S_y in the same control step
    vm = _independent_von_mises(np.c_[r.response, np.zeros((len(r.response), 2))], spec, cfg)
    crossing = int(np.argmax(vm > cfg.mushroom.yield_stress_Pa))
    assert vm[crossing] > cfg.mushroom.yield_stress_Pa
    # the root is checked after every physics step, so it fails in that very step (and so in
    # that control step)
    assert crossing == r.detach_index
    assert np.all(vm[:crossing] <= cfg.mushroom.yield_stress_Pa)


def test_no_root_of_the_spread_stretches_to_the_rise_that_counts_a_cap_freed() -> None:
    """The uproot floors its squeeze once the hand is ``freed_rise_m`` above the grasp, taking the
    root to have failed: the strongest root planned for (S_y x 1.5), at the softest E the real
    world draws (x 0.8), fails under a pull before it has stretched two thirds as far (2.25 of 3.6 mm)."""
    from mushroom_harvest.motion.pick import freed_rise_m
    from mushroom_harvest.pipeline import planning_config

    base = Config()
    plan_cfg = planning_config(base)
    cfg = plan_cfg.replace(mushroom={"young_modulus_Pa": base.mushroom.young_modulus_Pa
                                     * (1.0 - base.harvest.world_stiffness_spread)})
    spec = default_mushroom()
    f_fail = pull_failure_force_N(spec.stem_diameter, cfg.mushroom)
    r = ramp_load(spec, cfg, "axial", 1.3 * f_fail, duration_s=6.0)
    assert r.detach_index is not None
    stretch = float(np.max(r.response[: r.detach_index]))
    assert stretch == pytest.approx(cfg.mushroom.yield_stress_Pa * cfg.mushroom.root_length_m
                                    / cfg.mushroom.young_modulus_Pa, rel=0.15)
    assert stretch < 0.7 * freed_rise_m(plan_cfg)


@pytest.mark.parametrize("lever_m", [0.03, 0.045])
def test_side_force_fails_at_sy_i_over_hc(lever_m: float) -> None:
    cfg, spec = Config(), default_mushroom()
    f_fail = side_failure_force_N(spec.stem_diameter, lever_m, cfg.mushroom)
    r = ramp_load(spec, cfg, "side", 1.3 * f_fail, duration_s=6.0, lever_m=lever_m)
    assert r.detach_index is not None
    assert r.load[r.detach_index] == pytest.approx(f_fail, rel=0.10)
    sec = RootSection(spec.stem_diameter)
    k = root_stiffness(spec.stem_diameter, cfg.mushroom)
    # the tilt at failure is M_fail / K_bend
    assert r.response[r.detach_index] == pytest.approx(cfg.mushroom.yield_stress_Pa * sec.second_moment_m4 /
                                                       sec.fibre_m / k.bend_Nm_rad, rel=0.10)


def _gripped(friction: float, force_N: float) -> tuple[BedSim, Pose]:
    cfg = Config().replace(mushroom={"cap_lateral_friction": friction})
    sim = BedSim(single_mushroom_scene(), cfg)
    spec = sim.mushrooms[0].spec
    grasp = top_down(spec.cap_base_centre + spec.axis * margin_height(spec.cap_height) / 2.0)
    g = sim.add_gripper(grasp)
    g.close(force_N)
    for _ in range(40):
        sim.step_control()
    return sim, grasp


@pytest.mark.parametrize("force_N", [1.0, 3.0, 6.0])
def test_gripper_squeezes_with_the_commanded_force(force_N: float) -> None:
    sim, _ = _gripped(0.3, force_N)
    with sim:
        forces = []
        for _ in range(10):
            sim.step_control()
            forces.append(sim.grip_forces(0).sum())
        assert np.mean(forces) == pytest.approx(force_N, rel=0.10)


@pytest.mark.parametrize(("friction", "detaches"), [(0.3, False), (1.0, True)])
def test_ab_window_pure_vertical_pull_at_safe_force(friction: float, detaches: bool) -> None:
    """At f_safe total grip, a pure vertical pull slips off at cap friction 0.3 and uproots at 1.0."""
    sim, grasp = _gripped(friction, Config().gripper.f_safe_N)
    with sim:
        m, g = sim.mushrooms[0], sim.gripper
        assert g is not None
        apex0 = m.apex()
        for i in range(300):  # 3 s at 1 cm/s: 30 mm of travel
            sim.step_control(Pose(grasp.position + np.array([0.0, 0.0, 1e-4 * (i + 1)]), grasp.orientation))
        assert (not m.attached) == detaches
        if detaches:
            assert m.apex()[2] - apex0[2] > 0.025  # it came up with the gripper
        else:
            assert g.pose().position[2] - grasp.position[2] > 0.02  # the hand went up ...
            assert m.apex()[2] - apex0[2] < 0.002  # ... and the cap stayed


def test_scalar_von_mises_equals_the_model() -> None:
    """The per-step scalar stress of SimMushroom is eq. 2 of mushroom/model.py."""
    with BedSim(single_mushroom_scene(), Config().replace(sim={"gravity_m_s2": 0.0})) as sim:
        m = sim.mushrooms[0]
        for q in ([0.001, 0.05, -0.03, 0.1], [-0.002, 0.0, 0.08, -0.2], [0.0005, -0.01, 0.0, 0.0]):
            for j, v in enumerate(q):
                m.body.reset_joint(j, v)
            w = m.root_wrench()
            assert m.von_mises() == pytest.approx(float(root_stress(w.axial_N, w.bending_Nm, w.torque_Nm,
                                                                    m.spec.stem_diameter)[3]), rel=1e-12)


def test_restore_of_a_detached_state_matches_a_full_re_detach() -> None:
    """Restoring a state where the mushroom is already detached skips re-detaching it; that
    must give the same trajectory as detaching it afresh."""
    runs = []
    for force_full in (False, True):
        sim, _ = _gripped(1.0, 3.0)
        with sim:
            _trajectory(sim, 60)
            assert not sim.mushrooms[0].attached
            state = sim.save()
            _trajectory(sim, 10)
            if force_full:
                sim.mushrooms[0].reattach()  # so that the restore must detach it again
            sim.restore(state)
            runs.append(_trajectory(sim, 30))
    assert np.abs(runs[0] - runs[1]).max() < 1e-9


def _trajectory(sim: BedSim, n: int) -> np.ndarray:
    out = []
    g = sim.gripper
    assert g is not None
    for _ in range(n):
        target = g.target
        sim.step_control(Pose(target.position + np.array([0.0, 0.0, 2e-4]), target.orientation))
        out.append(np.r_[next(m.apex() for m in sim.mushrooms), g.tcp()])
    return np.array(out)


def test_restored_state_reproduces_the_trajectory_through_a_detachment() -> None:
    sim, _ = _gripped(1.0, 3.0)
    with sim:
        state = sim.save()
        first = _trajectory(sim, 80)
        detach_first = sim.detach_time_s[0]
        assert detach_first is not None, "the pull should uproot the mushroom at friction 1.0"
        sim.restore(state)
        assert sim.mushrooms[0].attached
        second = _trajectory(sim, 80)
        assert np.abs(first - second).max() < 1e-6
        assert sim.detach_time_s[0] == pytest.approx(detach_first)


def test_a_world_interrupted_while_it_connects_is_collected_quietly(monkeypatch) -> None:
    """A SIGTERM that lands inside ``pybullet.connect`` (the command line turns it into
    KeyboardInterrupt) must leave no "Exception ignored" traceback when the half-built client is
    collected: CI once saw one after a run's stop line."""
    import gc
    import sys

    import pybullet

    from mushroom_harvest.sim.bullet import World

    def interrupted(*_args, **_kwargs):
        raise KeyboardInterrupt

    unraisable: list[object] = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    monkeypatch.setattr(pybullet, "connect", interrupted)
    with pytest.raises(KeyboardInterrupt):
        World(Config().sim)
    gc.collect()
    assert unraisable == []
