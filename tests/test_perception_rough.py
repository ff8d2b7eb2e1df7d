"""Perception on rough beds (issue 19 part 3): the local casing surface, colour as a cue, ``ready``,
the perceived bed's measured casing in both engines, and flat beds measured as before."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest
import yaml

from mushroom_harvest.casing import Casing, grid_casing
from mushroom_harvest.config import Config, ConfigError, HarvestConfig
from mushroom_harvest.perception import PerceptionConfig
from mushroom_harvest.perception.detect import detect, write_detect_outputs
from mushroom_harvest.perception.estimate import Detection, estimate_mushrooms, mark_ready
from mushroom_harvest.perception.ground import LocalCasing, casing_and_colours
from mushroom_harvest.perception.inputs import read_cloud, write_cloud
from mushroom_harvest.perception.metrics import evaluate
from mushroom_harvest.perception.perceive import scan_scene
from mushroom_harvest.real2sim import MIN_STEM_HEIGHT_M, spec_from_detection
from mushroom_harvest.scene import Bed, Scene, generate_bed, scene_from_dict, sink_depth_m
from mushroom_harvest.sim.world import BedSim

READY_M = HarvestConfig().min_cap_diameter_m


def _surface_error_mm(bed: Bed, truth: Bed, scene: Scene | None = None) -> tuple[np.ndarray, np.ndarray]:
    """|perceived - true| casing height on a 5 mm grid over the bed (mm), and the mask of the
    points off the mushrooms' footprints."""
    hx, hy = (s / 2.0 - 0.005 for s in truth.size)
    x, y = np.meshgrid(np.arange(-hx, hx + 1e-9, 0.005), np.arange(-hy, hy + 1e-9, 0.005))
    off = np.ones(x.shape, dtype=bool)
    for m in (scene.mushrooms if scene else ()):
        c = m.cap_base_centre
        off &= np.hypot(x - c[0], y - c[1]) >= m.cap_diameter / 2.0 + 0.003
    return 1e3 * np.abs(bed.height_at(x, y) - truth.height_at(x, y)), off


# ----------------------------------------------------------------------------- clumps

@pytest.fixture(scope="module")
def clumpy() -> tuple[Scene, object]:
    """A bare rough casing with 25 clumps of up to 15 mm (harsher than the generator's 6 of up to
    10 mm), scanned from 4 views."""
    scene = Scene(Bed(casing=Casing("rough", amplitude_m=0.015, clumps=25, seed=1)), ())
    return scene, scan_scene(scene, PerceptionConfig(), seed=1, views=4)


def test_clumps_are_never_mushrooms(clumpy: tuple[Scene, object]) -> None:
    """Heights from the local casing surface: no detection on a bed of clumps alone, with colour or
    from geometry alone, where heights from the RANSAC plane report some clumps as caps (the
    control: the bed does stand out of any plane)."""
    _, result = clumpy
    assert isinstance(result.ground, LocalCasing)
    assert result.detections == []
    cfg = PerceptionConfig().estimate
    geometry, like = casing_and_colours(result.fusion.points, None, result.casing, cfg)
    assert like is None and estimate_mushrooms(result.fusion.points, cfg, seed=1, casing=geometry) == []
    assert len(estimate_mushrooms(result.fusion.points, cfg, seed=1, casing=result.casing)) > 0


def test_the_perceived_bed_of_a_rough_scan_is_its_surface(clumpy: tuple[Scene, object]) -> None:
    """The master's casing is what the scan saw: a grid casing within 1 mm (median) and 3 mm
    (95th percentile) of the true surface over the bed, against the 5-30 mm relief a plane leaves;
    it round-trips through a bed file."""
    scene, result = clumpy
    bed = result.perceived_bed(Bed())
    assert bed.casing.kind == "grid" and bed.size == Bed().size
    err, _ = _surface_error_mm(bed, scene.bed)
    lo, hi = scene.bed.surface.relief_bounds
    assert np.median(err) < 1.0 and np.percentile(err, 95) < 3.0
    assert 1e3 * (hi - lo) > 25.0                    # the relief that a flat bed would leave
    back = scene_from_dict(yaml.safe_load(yaml.safe_dump(Scene(bed, ()).to_dict()))).bed
    assert back == bed


# ----------------------------------------------------------------------------- caps partly sunk

@pytest.fixture(scope="module")
def sunk() -> tuple[Scene, object]:
    """The first generated rough bed (20 cm, 3 harvest-size caps, 4 pins) with a partly sunk cap."""
    for seed in range(100):
        scene = generate_bed(3, seed, casing="rough", pins=4, size=(0.2, 0.2))
        if any(m.cap_diameter >= READY_M and sink_depth_m(scene.bed, m) > 0.003 for m in scene.mushrooms):
            return scene, scan_scene(scene, PerceptionConfig(), seed=seed)
    raise AssertionError("no bed with a partly sunk cap")


def test_a_partly_sunk_cap_is_found(sunk: tuple[Scene, object]) -> None:
    """Every harvest-size cap, the sunk one too, is found ready, apex within 3 mm and axis within
    5 deg (the acceptance's medians are 2 mm and 3 deg; one sunk cap shows its band on one side
    only); the same from geometry alone."""
    scene, result = sunk
    harvest = {m.id for m in scene.mushrooms if m.cap_diameter >= READY_M}
    sunken = {m.id for m in scene.mushrooms if sink_depth_m(scene.bed, m) > 0.003} & harvest
    ev = evaluate(result.detections, scene)
    got = {m.mushroom_id: m for m in ev.matches}
    assert harvest <= set(got)
    for i in sunken:
        assert got[i].apex_error_mm < 3.0 and got[i].axis_error_deg < 5.0
    cfg = PerceptionConfig().estimate
    geometry, _ = casing_and_colours(result.fusion.points, None, result.casing, cfg)
    alone = {m.mushroom_id for m in evaluate(estimate_mushrooms(result.fusion.points, cfg, casing=geometry),
                                             scene).matches}
    assert sunken <= alone


def test_ready_follows_the_growers_rule(sunk: tuple[Scene, object]) -> None:
    """A detection is ready exactly when its cap diameter reaches ``harvest.min_cap_diameter_m``;
    every true harvest-size cap is matched by a ready detection, no pin or button by one; the key
    is checked like every other."""
    scene, result = sunk
    dets = result.detections
    assert dets and all(d.ready == (d.cap_diameter >= READY_M) for d in dets)
    truth = {m.id: m for m in scene.mushrooms}
    for m in evaluate(dets, scene).matches:
        det = min(dets, key=lambda d: float(np.linalg.norm(d.apex - truth[m.mushroom_id].apex)))
        assert det.ready == (truth[m.mushroom_id].cap_diameter >= READY_M)
    assert any(not d.ready for d in dets)                         # the bed's buttons are seen, not ready
    sizes = sorted(d.cap_diameter for d in dets)
    cut = 0.5 * (sizes[0] + sizes[-1])
    assert [d.ready for d in mark_ready(dets, cut)] == [d.cap_diameter >= cut for d in dets]
    assert all(d.to_dict()["ready"] is d.ready for d in dets)
    with pytest.raises(ConfigError, match="min_cap_diameter_m"):
        Config.from_dict({"harvest": {"min_cap_diameter_m": -0.01}})


def test_a_perceived_root_stands_on_the_perceived_casing(sunk: tuple[Scene, object]) -> None:
    """Real2Sim on a rough perceived bed puts each stem's root where its axis meets the perceived
    surface (within 0.1 mm), not on a plane."""
    _, result = sunk
    bed = result.perceived_bed(Bed(size=(0.2, 0.2)))
    assert bed.casing.kind == "grid"
    checked = 0
    for i, d in enumerate(result.detections):
        spec = spec_from_detection(i, d.apex, d.axis, d.cap_diameter, d.cap_height, bed.casing_height, bed=bed)
        if spec.stem_height > MIN_STEM_HEIGHT_M:            # else the stem is the prior's least, not the data's
            x, y, z = spec.position
            assert abs(z - float(bed.height_at(x, y))) < 1e-4
            checked += 1
    assert checked >= 3


# ----------------------------------------------------------------------------- colour

def _dome(centre: tuple[float, float], radius: float, top: float, spacing: float) -> np.ndarray:
    """Points on a spherical dome (rise 0.4 radius) with a 3 mm vertical margin band: a cap."""
    rise = 0.4 * radius
    big = (radius**2 + rise**2) / (2.0 * rise)
    g = np.arange(-radius, radius + spacing, spacing)
    x, y = (v.ravel() for v in np.meshgrid(g, g))
    r = np.hypot(x, y)
    keep = r <= radius
    x, y, r = x[keep], y[keep], r[keep]
    dome = np.column_stack([x, y, top - big + np.sqrt(big**2 - r**2)])
    phi = np.arange(0.0, 2 * np.pi, spacing / radius)
    zb = np.arange(top - rise - 0.003, top - rise, spacing)
    band = np.array([[radius * np.cos(p), radius * np.sin(p), z] for p in phi for z in zb])
    return np.vstack([dome, band]) + np.array([centre[0], centre[1], 0.0])


def test_colour_survives_detect_and_rejects_a_casing_coloured_cap(tmp_path: Path) -> None:
    """A coloured PLY (a dark casing, a white cap and a cap-shaped lump of casing colour) keeps its
    colours through ``detect`` (reading, downsampling, the written cloud.ply), and the colour cue
    drops the lump that geometry alone reports as a cap."""
    rng = np.random.default_rng(3)
    g = np.arange(-0.1, 0.1, 0.0015)
    x, y = (v.ravel() for v in np.meshgrid(g, g))
    casing = np.column_stack([x, y, rng.normal(0.0, 3e-4, x.size)])
    white = _dome((-0.04, 0.0), 0.02, 0.04, 0.0015)
    lump = _dome((0.04, 0.0), 0.02, 0.04, 0.0015)
    points = np.vstack([casing, white, lump])
    brown = np.array([0.30, 0.22, 0.15]) * rng.uniform(0.85, 1.15, (len(casing) + len(lump), 1))
    colors = np.vstack([brown[:len(casing)], np.tile([0.92, 0.88, 0.80], (len(white), 1)), brown[len(casing):]])
    ply = tmp_path / "bed.ply"
    write_cloud(ply, points, colors=colors)
    cloud = read_cloud(ply)
    assert cloud.colors is not None and np.abs(cloud.colors - colors).max() <= 1.0 / 255.0 + 1e-9
    result = detect(ply)
    assert result.fusion.colors is not None and len(result.fusion.colors) == len(result.fusion.points)
    tops = sorted(round(float(d.apex[0]), 2) for d in result.detections_input)
    assert tops == [-0.04]
    write_detect_outputs(result, tmp_path / "out", str(ply), "m", PerceptionConfig(), plot=False)
    assert read_cloud(tmp_path / "out" / "cloud.ply").colors is not None
    doc = json.loads((tmp_path / "out" / "detections.json").read_text())
    assert [d["ready"] for d in doc["mushrooms"]] == [True]
    plain = tmp_path / "plain.ply"
    write_cloud(plain, points)
    assert sorted(round(float(d.apex[0]), 2) for d in detect(plain).detections_input) == [-0.04, 0.04]


# ----------------------------------------------------------------------------- flat beds as before

def test_a_flat_scan_is_measured_from_its_plane_as_before() -> None:
    """On a flat bed the local surface is the RANSAC plane itself: the perceived bed is flat at the
    plane's height, and the detections are those heights from the plane give (today's path)."""
    scene = generate_bed(5, 7)
    result = scan_scene(scene, PerceptionConfig(), seed=7, views=4)
    assert result.ground is result.casing
    bed = result.perceived_bed(Bed())
    assert bed.casing.is_flat and abs(bed.casing_height) < 2e-3
    before = estimate_mushrooms(result.fusion.points, PerceptionConfig().estimate, seed=7, casing=result.casing)
    assert [d.apex.tolist() for d in result.detections] == [d.apex.tolist() for d in before]
    assert len(evaluate(result.detections, scene).matches) == len(scene.mushrooms)


# ----------------------------------------------------------------------------- the grid casing in the engines

def test_a_grid_casing_in_both_engines() -> None:
    """A measured (grid) casing is each engine's height field at its own samples: rays onto
    PyBullet's and MuJoCo's casing meet ``height_at`` (exact at the samples, bilinear between
    within the triangles' difference), and the bed reads back from YAML unchanged."""
    from mushroom_harvest.mjsim.model import build_uproot_model

    rng = np.random.default_rng(5)
    n = 81
    u = np.linspace(-1.0, 1.0, n)
    relief = 0.008 * np.sin(6.0 * u)[None, :] * np.cos(4.0 * u)[:, None] + rng.normal(0.0, 2e-4, (n, n))
    bed = Bed(casing_height=0.01, casing=grid_casing(0.005, relief))
    assert bed.surface.grid().z.shape == (n, n) and bed.surface.half_extent_m == (0.2, 0.2)
    assert scene_from_dict(yaml.safe_load(yaml.safe_dump(Scene(bed, ()).to_dict()))).bed == bed
    g = bed.surface.grid()
    xy = np.column_stack([rng.uniform(-0.15, 0.15, 200), rng.uniform(-0.15, 0.15, 200)])
    xy[:50] = np.column_stack([rng.choice(g.x[10:-10], 50), rng.choice(g.y[10:-10], 50)])   # on samples
    want = bed.height_at(xy[:, 0], xy[:, 1])
    # bilinear and either split of a cell into triangles differ by at most a quarter of its twist
    tol = float(np.abs(g.z[:-1, :-1] + g.z[1:, 1:] - g.z[1:, :-1] - g.z[:-1, 1:]).max()) / 4.0 + 1e-6
    with BedSim(Scene(bed, ())) as sim:
        hits = sim.world.p.rayTestBatch([[x, y, 1.0] for x, y in xy], [[x, y, -1.0] for x, y in xy])
        z = np.array([h[3][2] for h in hits])
    assert np.abs(z[:50] - want[:50]).max() < 1e-5 and np.abs(z - want).max() < tol
    cfg = Config()
    um = build_uproot_model(Scene(bed, ()), cfg, (np.ones(3), np.array([0.0, 0.0, 0.0, 1.0])), 0.06,
                            cfg.sim.physics_dt_s)
    d = mujoco.MjData(um.model)
    mujoco.mj_forward(um.model, d)
    gid = np.array([-1], dtype=np.int32)
    zm = np.array([1.0 - mujoco.mj_ray(um.model, d, np.array([x, y, 1.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1,
                                       gid) for x, y in xy])
    assert np.abs(zm[:50] - want[:50]).max() < 1e-5 and np.abs(zm - want).max() < tol


def test_a_rough_beds_colours_vary_per_bed_and_mushroom() -> None:
    """The simulated colour camera is tested on colours that vary: two beds' casings differ, a rough
    casing is textured (clumps, mottle), caps differ from one another and stand far brighter than
    the casing; the same bed looks the same twice."""
    from mushroom_harvest.perception.colour import luminance
    from mushroom_harvest.sim.appearance import bed_seed, draw_appearance

    a, b = (generate_bed(4, s, casing="rough") for s in (1, 2))
    la, lb = (draw_appearance(s, bed_seed(s)) for s in (a, b))
    assert la.casing_rgb != lb.casing_rgb
    assert la.texture is not None and la.texture.reshape(-1, 3).std(axis=0).min() > 2.0
    caps = np.array(list(la.cap_rgb.values()))
    assert len({tuple(c) for c in caps}) == len(caps)
    assert luminance(caps).min() > float(luminance(la.texture.reshape(-1, 3) / 255.0).max())
    again = draw_appearance(a, bed_seed(a))
    assert again.casing_rgb == la.casing_rgb and np.array_equal(again.texture, la.texture)
    assert bed_seed(replace(a, mushrooms=a.mushrooms[:-1])) != bed_seed(a)
    assert Detection(np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.04, 0.02, 1.0, 100).ready is False
