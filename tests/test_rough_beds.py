"""Rough beds: the casing surface (flat and rough), its file format, the generator's pins and
partly sunk caps, and the rough casing in both physics engines and the camera's world."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pybullet
import pytest
import yaml
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from mushroom_harvest.casing import GRID_TOLERANCE_M, Casing, parse_casing
from mushroom_harvest.cli import cli
from mushroom_harvest.config import Config, ConfigError
from mushroom_harvest.mjsim import experiments as mj_experiments
from mushroom_harvest.mjsim.model import add_casing, build_uproot_model, hold_timeconst_s
from mushroom_harvest.mjsim.uproot import STATE_SPEC, MjUprootSim
from mushroom_harvest.perception.camera import DepthFrame, SimulatedDepthCamera
from mushroom_harvest.perception.scan import look_at
from mushroom_harvest.scene import (
    CAP_CLEARANCE_M,
    MAX_CAP_HEIGHT_RATIO,
    Bed,
    MushroomSpec,
    Scene,
    _footprint,
    cap_clearance_m,
    default_mushroom,
    generate_bed,
    load_scene,
    scene_from_dict,
    sink_depth_m,
    stem_contact_gap_m,
)
from mushroom_harvest.sim import experiments as bullet_experiments
from mushroom_harvest.sim.arm import ArmModel
from mushroom_harvest.sim.bullet import Pose
from mushroom_harvest.sim.experiments import measure_stiffness
from mushroom_harvest.sim.world import BedSim

DEMO = Path(__file__).resolve().parents[1] / "src" / "mushroom_harvest" / "data" / "demo_bed.yaml"
ROUGH = Bed(casing=Casing("rough", seed=4))
ENGINES = ("pybullet", "mujoco")
#: a 5 mm pin: the generator's rules at the small end (cap height 0.52 d, stem 0.34 d, stem 0.7 d tall)
PIN = {"cap_diameter": 0.005, "cap_height": 0.0026, "stem_diameter": 0.0017, "stem_height": 0.0035}


def _points(bed: Bed, n: int, seed: int = 0) -> np.ndarray:
    """Random (x, y) over the modelled casing, 1 mm inside its edge."""
    hx, hy = bed.surface.half_extent_m
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (n, 2)) * [hx - 1e-3, hy - 1e-3]


# ----------------------------------------------------------------------------- format

def test_todays_flat_beds_are_unchanged(tmp_path: Path) -> None:
    """The demo bed loads as flat and saves byte for byte; a generated bed is the same with the
    new arguments at their defaults, and its values are those the generator gave before them."""
    scene = load_scene(DEMO)
    assert scene.bed.casing.is_flat and "casing" not in scene.to_dict()["bed"]
    scene.save(tmp_path / "demo.yaml")
    assert (tmp_path / "demo.yaml").read_text() == DEMO.read_text()
    xy = _points(scene.bed, 50)
    np.testing.assert_array_equal(scene.bed.height_at(xy[:, 0], xy[:, 1]), scene.bed.casing_height)
    bed = generate_bed(8, seed=3)
    assert bed.to_dict() == generate_bed(8, seed=3, casing="flat", pins=0).to_dict()
    assert bed.bed.casing.is_flat and all(m.position[2] == 0.0 for m in bed.mushrooms)
    # cap diameters and stem heights of generate_bed(8, seed=3) at git HEAD before rough beds
    assert [m.cap_diameter for m in bed.mushrooms] == [0.03671, 0.03727, 0.04085, 0.0516, 0.04459, 0.04994,
                                                       0.05441, 0.04198]
    assert [m.stem_height for m in bed.mushrooms] == [0.03664, 0.03361, 0.03097, 0.0414, 0.03084, 0.04342,
                                                      0.02608, 0.02687]


def test_rough_bed_round_trips_through_yaml_and_json(tmp_path: Path) -> None:
    scene = generate_bed(6, seed=2, casing="rough", pins=4)
    assert scene.to_dict()["bed"]["casing"] == {"kind": "rough", "amplitude_m": 0.01, "wavelength_m": 0.08,
                                                "clumps": 6, "clump_size_m": 0.03, "seed": 2}
    for name in ("b.yaml", "b.json"):
        scene.save(tmp_path / name)
        back = load_scene(tmp_path / name)
        assert back.bed == scene.bed
        assert [m.to_dict() for m in back.mushrooms] == [m.to_dict() for m in scene.mushrooms]
    # an explicit flat casing is the default one; a partial rough one takes the documented defaults
    assert scene_from_dict({"bed": {"casing": {"kind": "flat"}}, "mushrooms": []}).bed == Bed()
    assert parse_casing({"kind": "rough", "seed": 9}, "c") == Casing("rough", seed=9)


def _rough_bed(**casing: object) -> dict:
    return {"bed": {"casing": {"kind": "rough", **casing}}, "mushrooms": []}


def _on_rough(dz: float = 0.0, **changes: object) -> dict:
    """A rough bed with one default mushroom at (0.03, -0.02) on its surface (then moved ``dz`` up)."""
    x, y = 0.03, -0.02
    m = {"id": 0, "position": [x, y, float(ROUGH.height_at(x, y)) + dz], "cap_diameter": 0.045,
         "cap_height": 0.02, "stem_diameter": 0.015, "stem_height": 0.03}
    m.update(changes)
    return {"bed": ROUGH.to_dict(), "mushrooms": [m]}


@pytest.mark.parametrize(("data", "needle"), [
    (_rough_bed(amplitude_m=0.0), "bed.casing.amplitude_m = 0.0: out of range, must be 0.0 < x <= 0.1"),
    (_rough_bed(amplitude_m=-0.01), "amplitude_m = -0.01"),
    (_rough_bed(wavelength_m=0), "wavelength_m = 0"),
    (_rough_bed(clumps=-1), "clumps = -1"),
    (_rough_bed(clumps=2.5), "clumps = 2.5: must be a whole number"),
    (_rough_bed(clump_size_m=0.0), "clump_size_m = 0.0"),
    (_rough_bed(seed=-3), "seed = -3"),
    (_rough_bed(roughness=2), "bed.casing.roughness: unknown key for a rough casing"),
    ({"bed": {"casing": {"kind": "bumpy"}}}, "bed.casing.kind = 'bumpy': must be one of flat, rough"),
    ({"bed": {"casing": {"kind": "flat", "amplitude_m": 0.01}}}, "amplitude_m: unknown key for a flat casing"),
    ({"bed": {"casing": "rough"}}, "bed.casing = 'rough': expected a mapping"),
    (_on_rough(dz=0.004), "position"),
    (_on_rough(position=[0.5, 0.0, 0.0]), "outside the casing"),
    (_on_rough(stem_height=0.001, cap_height=0.02), "reaches"),
])
def test_malformed_rough_beds_give_one_clear_line(data: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as info:
        scene_from_dict(data, where="bed.yaml")
    assert needle in str(info.value) and "\n" not in str(info.value)
    assert str(info.value).startswith("bed.yaml")


def test_position_within_a_millimetre_of_the_surface_is_accepted() -> None:
    assert scene_from_dict(_on_rough(dz=0.0009)).mushrooms[0].position[2] == pytest.approx(
        float(ROUGH.height_at(0.03, -0.02)) + 0.0009)
    with pytest.raises(ConfigError, match="must be the casing height"):
        scene_from_dict(_on_rough(dz=-0.0011))


# ----------------------------------------------------------------------------- the surface

def test_rough_surface_field_follows_its_definition() -> None:
    """Mean level, bounds, linearity in the amplitude, the seed, the height offset, the analytic
    gradient against finite differences and the normal against the tangents."""
    surf = ROUGH.surface
    g = surf.grid()
    lo, hi = surf.relief_bounds
    assert lo <= g.z.min() and g.z.max() <= hi
    inside = (np.abs(g.x) <= 0.15)[None, :] & (np.abs(g.y) <= 0.15)[:, None]
    assert abs(g.z[inside].mean()) < 0.1 * ROUGH.casing.amplitude_m     # casing_height is the mean level
    assert g.z.max() - g.z.min() > ROUGH.casing.amplitude_m              # and it is rough: >1 cm peak to trough
    xy = _points(ROUGH, 200)
    x, y = xy[:, 0], xy[:, 1]
    doubled = replace(ROUGH, casing=replace(ROUGH.casing, amplitude_m=0.02))
    np.testing.assert_allclose(doubled.surface.relief_at(x, y), 2.0 * surf.relief_at(x, y), atol=1e-15)
    raised = replace(ROUGH, casing_height=0.05)
    np.testing.assert_allclose(raised.height_at(x, y), ROUGH.height_at(x, y) + 0.05, atol=1e-15)
    other = replace(ROUGH, casing=replace(ROUGH.casing, seed=5))
    assert np.abs(other.height_at(x, y) - ROUGH.height_at(x, y)).max() > 1e-3
    np.testing.assert_array_equal(Bed(casing=Casing("rough", seed=4)).height_at(x, y), ROUGH.height_at(x, y))
    e = 1e-6
    fd = np.stack([(surf.height_at(x + e, y) - surf.height_at(x - e, y)) / (2 * e),
                   (surf.height_at(x, y + e) - surf.height_at(x, y - e)) / (2 * e)], axis=1)
    np.testing.assert_allclose(surf.gradient_at(x, y), fd, atol=1e-6)
    n = surf.normal_at(x, y)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    tx = np.column_stack([np.ones_like(x), np.zeros_like(x), fd[:, 0]])
    ty = np.column_stack([np.zeros_like(x), np.ones_like(x), fd[:, 1]])
    assert np.abs((n * tx).sum(axis=1)).max() < 1e-5 and np.abs((n * ty).sum(axis=1)).max() < 1e-5
    above = np.column_stack([x, y, surf.height_at(x, y) + 0.01])   # perception's Casing protocol
    np.testing.assert_allclose(surf.height(above), 0.01, atol=1e-15)
    # flat: the plane casing_height, normal up
    flat = Bed(casing_height=0.012)
    np.testing.assert_array_equal(flat.height_at(x, y), 0.012)
    np.testing.assert_array_equal(flat.surface.normal_at(x, y), np.tile([0.0, 0.0, 1.0], (len(x), 1)))


def test_grid_samples_the_field_within_its_tolerance() -> None:
    g = ROUGH.surface.grid()
    assert g.x[0] == pytest.approx(-0.2) and g.x[-1] == pytest.approx(0.2)   # the bed plus 5 cm a side
    np.testing.assert_allclose(g.z, ROUGH.height_at(g.x[None, :], g.y[:, None]), atol=1e-15)
    xy = _points(ROUGH, 3000, seed=1)
    err = np.abs(g.interpolate(xy[:, 0], xy[:, 1]) - ROUGH.height_at(xy[:, 0], xy[:, 1]))
    assert err.max() < GRID_TOLERANCE_M
    assert ROUGH.surface.grid() is g  # cached: every engine of a bed reads the same samples


# ----------------------------------------------------------------------------- the generator

def _pairwise_clear(scene: Scene, min_gap: float) -> None:
    ms = scene.mushrooms
    for i, a in enumerate(ms):
        for b in ms[i + 1:]:
            dist = np.linalg.norm(a.cap_base_centre[:2] - b.cap_base_centre[:2])
            assert dist >= _footprint(a) + _footprint(b) + min_gap - 1e-9, (a.id, b.id)


def test_rough_generator_is_seeded_and_keeps_its_rules() -> None:
    n, k = 10, 12
    scene = generate_bed(n, seed=5, casing="rough", pins=k)
    again = generate_bed(n, seed=5, casing="rough", pins=k)
    assert scene.to_dict() == again.to_dict()
    assert generate_bed(n, seed=6, casing="rough", pins=k).to_dict() != scene.to_dict()
    # the pins come from their own stream: the harvest-size caps are those of the bed without pins
    alone = generate_bed(n, seed=5, casing="rough")
    assert [m.to_dict() for m in scene.mushrooms[:n]] == [m.to_dict() for m in alone.mushrooms]
    assert scene.bed.casing == Casing("rough", seed=5)
    bed = scene.bed
    harvest, pins = scene.mushrooms[:n], scene.mushrooms[n:]
    assert len(pins) == k and [m.id for m in scene.mushrooms] == list(range(n + k))
    assert all(0.035 <= m.cap_diameter <= 0.055 for m in harvest)
    assert all(0.005 <= m.cap_diameter <= 0.030 for m in pins)
    assert min(m.cap_diameter for m in pins) < 0.010          # pins, not only buttons
    for m in scene.mushrooms:
        assert m.cap_height <= MAX_CAP_HEIGHT_RATIO * m.cap_diameter and m.stem_diameter < m.cap_diameter
        assert m.position[2] == pytest.approx(float(bed.height_at(*m.position[:2])), abs=1e-12)
        assert cap_clearance_m(bed, m) >= CAP_CLEARANCE_M - 1e-9
        assert m.tilt_deg <= 8.0 + 1e-6
    _pairwise_clear(scene, 0.0003)
    scene_from_dict(scene.to_dict())  # and it validates
    flat_pins = generate_bed(n, seed=5, pins=k)
    assert [m.to_dict() for m in flat_pins.mushrooms[:n]] == [m.to_dict() for m in generate_bed(n, seed=5).mushrooms]
    assert all(m.position[2] == 0.0 for m in flat_pins.mushrooms)
    _pairwise_clear(flat_pins, 0.0003)


def test_a_share_of_harvest_caps_grows_partly_sunk() -> None:
    """With sunk_share 1 most harvest-size caps sink 20-40% of its height below the casing
    beside it, with 0 hardly any does; the default share is about 30%."""
    def sunk(share: float | None, seeds: range) -> list[float]:
        kw = {} if share is None else {"sunk_share": share}
        out = []
        for s in seeds:
            scene = generate_bed(10, seed=s, casing="rough", **kw)
            out += [sink_depth_m(scene.bed, m) / m.cap_height for m in scene.mushrooms]
        return out

    every = np.array(sunk(1.0, range(2)))
    assert (every >= 0.2 - 1e-3).mean() >= 0.6 and every.max() <= 0.4 + 0.01
    assert (np.array(sunk(0.0, range(2))) >= 0.2).mean() <= 0.1
    share = (np.array(sunk(None, range(4))) >= 0.2 - 1e-3).mean()
    assert 0.15 <= share <= 0.5


def test_cli_generates_and_checks_rough_beds(tmp_path: Path) -> None:
    out = tmp_path / "rough.yaml"
    r = CliRunner().invoke(cli, ["scene", "generate", "--n", "5", "--seed", "3", "--casing", "rough",
                                 "--pins", "4", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert load_scene(out).to_dict() == generate_bed(5, 3, casing="rough", pins=4).to_dict()
    r = CliRunner().invoke(cli, ["scene", "check", str(out)])
    assert r.exit_code == 0 and "9 mushrooms, rough casing" in r.output
    data = yaml.safe_load(out.read_text())
    data["mushrooms"][2]["position"][2] += 0.01   # lifted off the casing
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    res = subprocess.run([sys.executable, "-m", "mushroom_harvest.cli", "scene", "check", str(bad)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "mushrooms[2].position" in res.stderr


# ----------------------------------------------------------------------------- the engines

def test_pybullet_casing_heights_match_height_at() -> None:
    """Rays down onto the real world's (and the planner's arm model's) height field, and a small
    sphere's closest point on it, lie on ``height_at`` to the grid's tolerance."""
    bed = replace(ROUGH, casing_height=0.03)
    xy = _points(bed, 400)
    want = bed.height_at(xy[:, 0], xy[:, 1])
    with BedSim(Scene(bed, ())) as sim:
        p = sim.world.p
        hits = p.rayTestBatch([[x, y, 1.0] for x, y in xy], [[x, y, -1.0] for x, y in xy])
        assert {h[0] for h in hits} == {sim.casing.uid}
        z = np.array([h[3][2] for h in hits])
        assert np.abs(z - want).max() < GRID_TOLERANCE_M
        ball = sim.world.collision_shape(shapeType=pybullet.GEOM_SPHERE, radius=0.005)
        for x, y in xy[:20]:
            top = float(bed.height_at(x, y)) + 0.008
            body = sim.world.multibody(baseMass=0.0, baseCollisionShapeIndex=ball, basePosition=[x, y, top])
            c = min(p.getClosestPoints(body.uid, sim.casing.uid, 0.05), key=lambda c: c[8])  # one per triangle
            on_casing = np.array(c[6])
            assert abs(on_casing[2] - float(bed.height_at(*on_casing[:2]))) < GRID_TOLERANCE_M
            # ground truth: the distance from the centre to a fine sampling of the surface, less r
            u = np.linspace(-0.012, 0.012, 121)
            gx, gy = np.meshgrid(x + u, y + u)
            surf = np.stack([gx, gy, bed.height_at(gx, gy)], axis=-1)
            true = np.linalg.norm(surf - [x, y, top], axis=-1).min() - 0.005
            assert c[8] == pytest.approx(true, abs=3e-4)
            p.removeBody(body.uid)
    with ArmModel(Config(), Pose.of((-0.55, 0.0, 0.0)), bed) as arm:
        hits = arm.p.rayTestBatch([[x, y, 1.0] for x, y in xy], [[x, y, -1.0] for x, y in xy])
        assert {h[0] for h in hits} == {arm.casing.uid}
        assert np.abs(np.array([h[3][2] for h in hits]) - want).max() < GRID_TOLERANCE_M


def test_mujoco_casing_heights_match_height_at() -> None:
    bed = replace(ROUGH, casing_height=0.03)
    cfg = Config()
    um = build_uproot_model(Scene(bed, ()), cfg, (np.array([1.0, 1.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0])),
                            0.06, cfg.sim.physics_dt_s)
    m = um.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    casing = m.geom("casing").id
    assert m.geom_type[casing] == mujoco.mjtGeom.mjGEOM_HFIELD
    xy = _points(bed, 400)
    gid = np.array([-1], dtype=np.int32)
    z = []
    for x, y in xy:
        dist = mujoco.mj_ray(m, d, np.array([x, y, 1.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, gid)
        assert gid[0] == casing
        z.append(1.0 - dist)
    assert np.abs(np.array(z) - bed.height_at(xy[:, 0], xy[:, 1])).max() < GRID_TOLERANCE_M


@pytest.mark.parametrize("engine", ENGINES)
def test_dropped_cubes_come_to_rest_on_the_surface(engine: str) -> None:
    """Collision, not only rays: 20 mm cubes dropped 2 cm come to rest with their lowest corner on
    the casing (within 1 mm), at the model's own contact softness in MuJoCo."""
    half = 0.01
    xy = np.array([(0.01, 0.02), (-0.1, 0.05), (0.07, -0.12), (0.12, 0.1), (-0.05, -0.05)])
    corners = np.array([[sx, sy, -half] for sx in (-half, half) for sy in (-half, half)])
    start = [[x, y, float(ROUGH.height_at(x, y)) + 0.02 + half] for x, y in xy]
    if engine == "pybullet":
        with BedSim(Scene(ROUGH, ())) as sim:
            col = sim.world.collision_shape(shapeType=pybullet.GEOM_BOX, halfExtents=[half] * 3)
            cubes = [sim.world.multibody(baseMass=0.02, baseCollisionShapeIndex=col, basePosition=p) for p in start]
            sim.settle(1.0)
            poses = [(c.pose().position, c.pose().orientation) for c in cubes]
    else:
        cfg = Config()
        s = mujoco.MjSpec()
        s.option.timestep = cfg.sim.physics_dt_s
        s.option.gravity = [0.0, 0.0, -cfg.sim.gravity_m_s2]
        add_casing(s, ROUGH, cfg, [hold_timeconst_s(cfg), 1.0])
        for i, p in enumerate(start):
            body = s.worldbody.add_body(name=f"cube{i}", pos=p)
            body.add_freejoint()
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[half] * 3, mass=0.02, contype=1, conaffinity=0)
        m = s.compile()
        d = mujoco.MjData(m)
        for _ in range(round(1.0 / m.opt.timestep)):
            mujoco.mj_step(m, d)
        poses = [(d.qpos[7 * i:7 * i + 3], np.roll(d.qpos[7 * i + 3:7 * i + 7], -1)) for i in range(len(start))]
    for pos, quat in poses:
        c = np.asarray(pos) + Rotation.from_quat(quat).apply(corners)
        assert abs((c[:, 2] - ROUGH.height_at(c[:, 0], c[:, 1])).min()) < 1e-3


def _still(scene: Scene, engine: str, seconds: float) -> tuple[float, bool, int]:
    """(the largest apex displacement after ``seconds`` left alone (m), all attached, contacts of
    mushrooms with the casing at the end)."""
    want = np.array([m.apex for m in scene.mushrooms])
    if engine == "pybullet":
        with BedSim(scene) as sim:
            roots = np.array([m.stem_pose().position for m in sim.mushrooms])
            np.testing.assert_allclose(roots, [m.position for m in scene.mushrooms], atol=1e-6)
            sim.settle(seconds)
            apex = np.array([m.apex() for m in sim.mushrooms])
            touching = len(sim.world.p.getContactPoints(bodyA=sim.casing.uid))
            return float(np.linalg.norm(apex - want, axis=1).max()), all(m.attached for m in sim.mushrooms), touching
    u = MjUprootSim(scene, scene.mushrooms[0].id, Config(), park_hand=True)
    try:
        np.testing.assert_allclose(u.apexes(), want, atol=1e-9)
        u.hold(seconds)
        model = u.master_model.model
        d = mujoco.MjData(model)
        mujoco.mj_setState(model, d, u.physics, STATE_SPEC)
        mujoco.mj_forward(model, d)
        casing = model.geom("casing").id
        touching = sum(casing in (c.geom1, c.geom2) for c in d.contact[:d.ncon])
        return float(np.linalg.norm(u.apexes() - want, axis=1).max()), bool(u.attached_all.all()), touching
    finally:
        u.close()


@pytest.mark.parametrize("engine", ENGINES)
def test_a_rough_bed_with_pins_left_alone_stays_put(engine: str) -> None:
    """Roots on slopes hold their mushrooms where the bed says, and no stem or cap shape rests
    on the casing (the root carries each mushroom)."""
    scene = generate_bed(8, seed=7, casing="rough", pins=8)
    moved, attached, touching = _still(scene, engine, 1.0)
    assert attached and moved < 1e-3 and touching == 0


def _steep_spot(bed: Bed, spec: MushroomSpec, min_slope: float, away_from: MushroomSpec | None = None
                ) -> MushroomSpec:
    """``spec`` upright at the steepest grid point (slope >= ``min_slope``) where its cap clears
    the casing (and 6 cm from ``away_from``)."""
    g = bed.surface.grid()
    gx, gy = np.meshgrid(g.x, g.y)
    inner = (np.abs(gx) < 0.12) & (np.abs(gy) < 0.12)
    if away_from is not None:
        inner &= np.hypot(gx - away_from.position[0], gy - away_from.position[1]) > 0.06
    slope = np.linalg.norm(bed.surface.gradient_at(gx, gy), axis=-1)
    for k in np.argsort(-np.where(inner, slope, 0.0), axis=None):
        x, y = float(gx.flat[k]), float(gy.flat[k])
        cand = replace(spec, position=(x, y, float(bed.height_at(x, y))))
        stem_clear = stem_contact_gap_m(bed, cand, 0.0) < 0.8 * cand.stem_height
        if cap_clearance_m(bed, cand) >= CAP_CLEARANCE_M and stem_clear:
            assert slope.flat[k] >= min_slope
            return cand
    raise AssertionError("no spot")


@pytest.mark.parametrize("engine", ENGINES)
def test_a_5mm_pin_on_a_slope_stands_still(engine: str) -> None:
    pin = _steep_spot(ROUGH, default_mushroom(**PIN), min_slope=0.4)
    big = replace(_steep_spot(ROUGH, default_mushroom(stem_height=0.04), min_slope=0.3, away_from=pin), id=1)
    moved, attached, touching = _still(Scene(ROUGH, (pin, big)), engine, 0.5)
    assert attached and moved < 1e-3 and touching == 0


@pytest.mark.parametrize("engine", ENGINES)
def test_a_pins_root_stiffness_follows_eq1(engine: str) -> None:
    """Eq. 1 for the pin's 1.7 mm stem, written out here: K_pull = E A / L, K_bend = a G A L,
    K_rot = G J / L with A = pi d^2 / 4, J = pi d^4 / 32, G = E / (2 (1 + nu))."""
    cfg = Config()
    mat, d = cfg.mushroom, PIN["stem_diameter"]
    E, L = mat.young_modulus_Pa, mat.root_length_m
    G = E / (2.0 * (1.0 + mat.poisson_ratio))
    A, J = math.pi * d**2 / 4.0, math.pi * d**4 / 32.0
    ramp = {"pybullet": bullet_experiments.ramp_load, "mujoco": mj_experiments.ramp_load}[engine]
    got = measure_stiffness(default_mushroom(**PIN), cfg, ramp)
    assert got["pull_N_m"] == pytest.approx(E * A / L, rel=0.05)
    assert got["bend_Nm_rad"] == pytest.approx(mat.bend_anisotropy * G * A * L, rel=0.05)
    assert got["rot_Nm_rad"] == pytest.approx(G * J / L, rel=0.05)


def test_the_camera_sees_the_rough_casing() -> None:
    """The real world's depth camera renders the height field: back-projected pixels lie on
    ``height_at`` (what a perception that is not a plane will fit)."""
    with BedSim(Scene(ROUGH, ())) as sim:
        cam = SimulatedDepthCamera(sim)
        pose = look_at((0.0, 0.0, 0.45), (0.0, 0.0, 0.0))
        depth, _ = cam.render_clean(pose)
    pts = DepthFrame(depth, cam.intrinsics, pose).points_world(stride=4)
    inside = (np.abs(pts[:, 0]) < 0.18) & (np.abs(pts[:, 1]) < 0.18)
    pts = pts[inside]
    assert len(pts) > 1000
    err = np.abs(pts[:, 2] - ROUGH.height_at(pts[:, 0], pts[:, 1]))
    assert np.median(err) < 1e-4 and err.max() < 1e-3
