"""Grasping a cap near a rough casing: the hand held higher up the rim where the casing stands close
under the fingers (``motion.pick.casing_grip_height``, ``grasp_yaw``), the grip height's way into
the master (``MushroomSpec.grip_height_m``), scan points no detection explains, pins at rest, and
the selective counts summed over beds (``evaluate.selective_totals``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mushroom_harvest.casing import grid_casing
from mushroom_harvest.config import Config, ConfigError, load_config
from mushroom_harvest.evaluate import aggregate, selective_totals
from mushroom_harvest.hand import top_down
from mushroom_harvest.motion.pick import casing_grip_height, grasp_yaw, unmodelled_points
from mushroom_harvest.scene import Bed, MushroomSpec, parse_mushroom
from mushroom_harvest.sim.arm import ArmModel, UnreachableError
from mushroom_harvest.sim.bullet import Pose
from mushroom_harvest.task import grasp_opening_m, grip_height

CFG = Config()
SPACING_M = 0.002
#: a 40 mm cap on a 5 mm stem rooted at the origin: at the band's middle (7 mm up) the finger tips
#: (9 mm under the TCP) would be 2 mm under a casing at the root's height
SUNK = MushroomSpec(id=0, position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0), cap_diameter=0.040,
                    cap_height=0.016, stem_diameter=0.013, stem_height=0.005)


def _bed(step_m: float = 0.0, step_from_x_m: float = 0.03) -> Bed:
    """A measured casing at the root's height, ``step_m`` higher where x > ``step_from_x_m``."""
    n = round(0.4 / SPACING_M) + 1
    x = (np.arange(n) - (n - 1) / 2) * SPACING_M
    relief = np.where(x[None, :] > step_from_x_m, step_m, 0.0) * np.ones((n, 1))
    return Bed(casing=grid_casing(SPACING_M, relief))


def _model(bed: Bed, cfg: Config = CFG) -> ArmModel:
    h = cfg.harvest
    return ArmModel(cfg, Pose.of((h.arm_base_x_m, h.arm_base_y_m, h.arm_base_z_m)), bed, [SUNK])


def _hand_casing_gap_m(model: ArmModel, height_m: float, yaw: float) -> float:
    """PyBullet's distance from the open hand at the grasp to the casing height field."""
    tcp = np.asarray(SUNK.position) + SUNK.axis * height_m
    q = model.ik(tcp, top_down(tcp, yaw).orientation, None, restarts=4)
    model.set_q(q, grasp_opening_m(SUNK))
    pts = model.p.getClosestPoints(model.hand.body.uid, model.casing.uid, 0.05)
    return min(c[8] for c in pts)


def test_flat_casing_keeps_the_band_middle():
    tall = replace(SUNK, stem_height=0.03)
    height, why = casing_grip_height(tall, Bed(), 0.3, grasp_opening_m(tall), CFG)
    assert why == "" and height == pytest.approx(grip_height(tall))


def test_raised_grip_clears_the_casing_in_the_physics_model():
    """The raised hand's fingers stand the configured clearance off PyBullet's height field (a
    check of the footprint against the engine's own geometry); at the band's middle they are in it."""
    bed = _bed()
    height, why = casing_grip_height(SUNK, bed, 0.0, grasp_opening_m(SUNK), CFG)
    assert height is not None, why
    clearance = CFG.harvest.finger_casing_clearance_m
    assert height == pytest.approx(grip_height(SUNK) + 0.002 + clearance, abs=1e-9)   # the tips 2 mm under, raised
    with _model(bed) as model:
        assert _hand_casing_gap_m(model, height, 0.0) == pytest.approx(clearance, abs=4e-4)
        assert _hand_casing_gap_m(model, grip_height(SUNK), 0.0) < 0.0


def test_casing_too_high_for_the_rim_is_refused():
    bed = _bed(step_m=0.008, step_from_x_m=-1.0)   # the casing 8 mm up all round: above the 4 mm band
    height, why = casing_grip_height(SUNK, bed, 0.0, grasp_opening_m(SUNK), CFG)
    assert height is None and "stands too high" in why
    with _model(bed) as model, pytest.raises(UnreachableError, match="stands too high"):
        grasp_yaw(model, SUNK, 0.0, None, grasp_opening_m(SUNK), CFG.harvest.approach_height_m)


def test_grasp_yaw_prefers_the_lowest_grip():
    """A 3 mm step in the casing beside the cap: asked for fingers closing along x (yaw 90 deg, one
    finger on the step), the hand turns to close along y, where it holds the cap lowest."""
    bed = _bed(step_m=0.003, step_from_x_m=0.024)
    opening = grasp_opening_m(SUNK)
    on_step, _ = casing_grip_height(SUNK, bed, np.pi / 2, opening, CFG)
    off_step, _ = casing_grip_height(SUNK, bed, 0.0, opening, CFG)
    assert on_step is not None and off_step is not None and on_step > off_step + 0.002
    with _model(bed) as model:
        yaw, height = grasp_yaw(model, SUNK, np.pi / 2, None, opening, CFG.harvest.approach_height_m)
    assert height == pytest.approx(off_step, abs=1e-4)
    close_dir = np.array([-np.sin(yaw), np.cos(yaw)])
    assert abs(close_dir[1]) > 0.95


THIN_FINGERTIPS = Path(__file__).resolve().parents[1] / "configs" / "thin_fingertips.yaml"


def test_thin_fingertips_hold_a_sunk_cap_lower_where_the_casing_rises_off_its_rim():
    """The casing 3 mm higher from 30-32 mm off the cap's axis, the fingers closing across the step:
    the Franka fingers (outer faces 25-33 mm out) stand over it and hold the cap 3 mm higher than
    the thin fingertips (25-29 mm), which clear it; and in PyBullet the raised hand of the thin
    configuration stands its clearance off the casing (the engine's fingers follow the file)."""
    thin = load_config(THIN_FINGERTIPS)
    assert (thin.gripper.finger_width_m, thin.gripper.finger_thickness_m) == (0.012, 0.004)
    franka_cfg = CFG.replace(harvest={"finger_casing_clearance_m": thin.harvest.finger_casing_clearance_m})
    bed = _bed(step_m=0.003, step_from_x_m=0.031)   # (the step rises between the samples at 30 and 32 mm)
    opening = grasp_opening_m(SUNK)
    across_x = np.pi / 2   # closing along x
    franka, _ = casing_grip_height(SUNK, bed, across_x, opening, franka_cfg)   # the same clearance
    slim, _ = casing_grip_height(SUNK, bed, across_x, opening, thin)
    assert franka is not None and slim is not None
    assert franka - slim == pytest.approx(0.003, abs=2e-4)
    with _model(bed, thin) as model:
        assert _hand_casing_gap_m(model, slim, across_x) == pytest.approx(thin.harvest.finger_casing_clearance_m,
                                                                          abs=4e-4)


def test_grip_height_travels_with_the_spec():
    raised = replace(SUNK, grip_height_m=0.012)
    assert grip_height(raised) == 0.012
    assert np.allclose(Rotation.from_quat(raised.orientation).apply([0, 0, 1]), raised.axis)
    back = parse_mushroom(raised.to_dict(), "m")
    assert back.grip_height_m == 0.012 and back == raised
    assert "grip_height_m" not in SUNK.to_dict()      # bed files without it read and write as before
    with pytest.raises(ConfigError, match="grip_height_m"):
        parse_mushroom({**SUNK.to_dict(), "grip_height_m": 0.5}, "m")


def _bed_summary(ready: int, harvested: int, small: int, standing: int, torn: int, bruised: int) -> dict:
    ms = [{"harvested": i < harvested, "bruised": i < bruised, "small": False} for i in range(ready)]
    ms += [{"harvested": False, "bruised": False, "small": True} for _ in range(small)]
    return {"mushrooms": ms, "ready_total": ready, "ready_harvested": harvested, "small_total": small,
            "left_standing": standing, "small_disturbed": small - standing - torn, "small_torn_out": torn,
            "harvested": harvested, "collateral_detached": torn, "wall_s": 1.0, "bed": 0, "success_rate": 0.0,
            "time_per_mushroom_s": {"robot_motion": 1.0, "computation": 1.0, "split": {}}}


def test_selective_totals_over_beds():
    beds = [_bed_summary(6, 5, 8, 7, 1, 0), _bed_summary(4, 4, 8, 6, 0, 1)]
    out = selective_totals(beds)
    assert (out["ready_total"], out["ready_harvested"], out["small_total"]) == (10, 9, 16)
    assert (out["left_standing"], out["small_disturbed"], out["small_torn_out"], out["bruised"]) == (13, 2, 1, 1)
    assert out["ready_harvest_rate"] == pytest.approx(0.9)
    assert out["small_left_rate"] == pytest.approx(13 / 16)
    agg = aggregate(beds)
    assert agg["ready_harvest_rate"] == pytest.approx(0.9) and agg["per_bed"][1]["small_torn_out"] == 0


def test_points_no_detection_explains_block_the_fingers():
    """A pin the scan saw but no detection became (a column of points beside the cap): the yaws
    whose fingers would descend on it are refused, the others kept; points on the target's own cap
    and on the casing are not obstacles."""
    tall = replace(SUNK, stem_height=0.012)    # the finger tips 5 mm above the casing
    bed = Bed()
    opening = grasp_opening_m(tall)
    # where the fingers of a yaw-0 grasp come down: closing along y, fingers at y = +-(opening/2 + 4 mm)
    y_finger = opening / 2.0 + CFG.gripper.finger_thickness_m / 2.0
    pin = np.array([[dx, y_finger + dy, z] for dx in (-0.002, 0.0, 0.002) for dy in (-0.002, 0.0, 0.002)
                    for z in (0.006, 0.009)])
    on_cap = np.array([[0.01, 0.0, 0.012 + 0.01], [0.0, -0.015, 0.012 + 0.002]])
    on_casing = np.array([[0.0, y_finger, 0.001], [0.0, -y_finger, 0.002]])
    pts = unmodelled_points(np.vstack([pin, on_cap, on_casing]), bed, [tall])
    assert len(pts) == len(pin)
    with ArmModel(CFG, Pose.of((CFG.harvest.arm_base_x_m, 0.0, 0.0)), bed, [tall]) as model:
        yaw_free, _ = grasp_yaw(model, tall, 0.0, None, opening, CFG.harvest.approach_height_m)
        assert abs(np.cos(yaw_free)) > 0.99                       # nothing in the way: the detector's yaw
        yaw, _ = grasp_yaw(model, tall, 0.0, None, opening, CFG.harvest.approach_height_m, pts)
        assert abs(np.cos(yaw)) < 0.99                            # turned off the pin
        with pytest.raises(UnreachableError, match="no detection explains"):
            ring = np.array([[r * np.cos(a), r * np.sin(a), 0.008] for a in np.linspace(0, 2 * np.pi, 72)
                             for r in (y_finger - 0.002, y_finger, y_finger + 0.002)])
            grasp_yaw(model, tall, 0.0, None, opening, CFG.harvest.approach_height_m, ring)


def test_generated_pins_stand_at_rest():
    """No root of a generated rough bed with pins fails while nothing touches it: clustered pins
    keep ``pin_touch_gap_m`` from their neighbour (at the harvest caps' 0.3-1.5 mm, 7 of 96 pins on
    12 such beds tore out at rest: PyBullet's convex caps start interpenetrated)."""
    from mushroom_harvest.scene import generate_bed
    from mushroom_harvest.sim.world import BedSim

    for seed in (2100, 2101, 2102, 2103):
        scene = generate_bed(6, seed=seed, casing="rough", pins=8)
        with BedSim(scene, CFG) as sim:
            sim.settle(0.3)
            torn = [m.spec.id for m in sim.mushrooms if not m.attached]
        assert torn == [], f"seed {seed}: roots failed at rest: {torn}"
