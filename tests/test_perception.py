"""Perception (issue 5): camera and noise model, ICP, TSDF fusion, instance separation, the cap fit,
the metrics, the ``scan`` command, and a reduced acceptance run on generated beds."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from mushroom_harvest.config import ConfigError
from mushroom_harvest.mushroom.geometry import cap_profile_radius, margin_height, sphere_radius
from mushroom_harvest.perception import NoiseConfig, PerceptionConfig
from mushroom_harvest.perception.camera import (
    SimulatedDepthCamera,
    add_depth_noise,
    depth_from_buffer,
    stereo_sigma_m,
)
from mushroom_harvest.perception.estimate import (
    Detection,
    estimate_mushrooms,
    fit_casing_plane,
    height_map,
    split_instances,
)
from mushroom_harvest.perception.fusion import fuse, vgn_origin
from mushroom_harvest.perception.metrics import evaluate, in_clusters
from mushroom_harvest.perception.perceive import scan_scene
from mushroom_harvest.perception.scan import arc_poses, capture_scan, look_at, refine_poses, rigid
from mushroom_harvest.scene import Bed, MushroomSpec, Scene, generate_bed
from mushroom_harvest.sim.world import BedSim

CLEAN = PerceptionConfig().replace(noise={"model": "none"})


# ----------------------------------------------------------------------------- camera

def test_depth_buffer_conversion_inverts_the_projection() -> None:
    near, far = 0.05, 2.0
    z = np.array([0.06, 0.3, 0.45, 1.0, 1.9])
    ndc = (far + near) / (far - near) - 2.0 * far * near / ((far - near) * z)   # OpenGL z_ndc of depth z
    assert np.allclose(depth_from_buffer((ndc + 1.0) / 2.0, near, far), z, rtol=1e-6)


@pytest.mark.parametrize("eye", [(0.0, 0.0, 0.4), (0.25, 0.1, 0.35)])
def test_rendered_depth_of_the_casing_plane(eye: tuple[float, float, float]) -> None:
    """Every pixel that sees the casing reads the distance along the optical axis to the plane
    z = 0, straight down and oblique (an error of the pinhole model, e.g. a half-pixel offset of
    the renderer, shows up as a depth gradient error)."""
    with BedSim(Scene(Bed(), ())) as sim:
        cam = SimulatedDepthCamera(sim, CLEAN)
        pose = look_at(eye, (0.0, 0.0, 0.0))
        depth, _ = cam.render_clean(pose)
    k = cam.intrinsics
    v, u = np.nonzero(depth > 0)
    rays = np.column_stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(len(u))]) @ pose[:3, :3].T
    z_expected = -pose[2, 3] / rays[:, 2]
    hit = pose[:3, 3] + z_expected[:, None] * rays
    inner = np.all(np.abs(hit[:, :2]) < 0.18, axis=1)          # away from the casing's edges
    assert inner.sum() > 50_000
    assert np.abs(depth[v, u][inner] - z_expected[inner]).max() < 5e-5


def test_noise_sigma_grows_with_depth_squared() -> None:
    cfg = NoiseConfig(depth_unit_m=0.0, edge_dropout=0.0, missing_rate=0.0)
    fx = 425.0
    stds = []
    for z in (0.3, 0.6):
        clean = np.full((200, 200), z, dtype=np.float32)
        err = add_depth_noise(clean, fx, cfg, np.random.default_rng(1)).astype(float) - z
        sigma = float(stereo_sigma_m(z, fx, cfg))
        assert sigma == pytest.approx(z * z * cfg.subpixel_px / (fx * cfg.baseline_m))
        assert err.std() == pytest.approx(sigma, rel=0.03)
        assert abs(err.mean()) < 4 * sigma / math.sqrt(err.size)
        stds.append(err.std())
    assert stds[1] / stds[0] == pytest.approx(4.0, rel=0.05)


def test_noise_quantisation_missing_pixels_and_edge_dropout() -> None:
    rng = np.random.default_rng(2)
    flat = np.full((300, 300), 0.45, dtype=np.float32)
    q = add_depth_noise(flat, 425.0, NoiseConfig(depth_unit_m=0.001, edge_dropout=0.0, missing_rate=0.05), rng)
    valid = q > 0
    assert np.allclose(q[valid] / 0.001, np.round(q[valid] / 0.001), atol=1e-3)
    n = flat.size
    assert abs((~valid).mean() - 0.05) < 4 * math.sqrt(0.05 * 0.95 / n)
    # A depth step: only the pixels at the discontinuity drop out.
    step = np.full((100, 100), 0.4, dtype=np.float32)
    step[:, 50:] = 0.5
    cfg = NoiseConfig(edge_dropout=1.0, missing_rate=0.0, edge_width_px=1)
    out = add_depth_noise(step, 425.0, cfg, rng)
    assert np.all(out[:, 49:51] == 0) and np.all(out[:, :49] > 0) and np.all(out[:, 51:] > 0)
    half = add_depth_noise(step, 425.0, NoiseConfig(edge_dropout=0.5, missing_rate=0.0), rng)
    assert abs((half[:, 49:51] == 0).mean() - 0.5) < 4 * math.sqrt(0.25 / 200)
    # Same seed, same frame; switched off, the clean frame.
    a = add_depth_noise(step, 425.0, NoiseConfig(), np.random.default_rng(7))
    b = add_depth_noise(step, 425.0, NoiseConfig(), np.random.default_rng(7))
    assert np.array_equal(a, b)
    assert np.array_equal(add_depth_noise(step, 425.0, NoiseConfig(model="none"), rng), step)


def test_perception_config_validation() -> None:
    assert PerceptionConfig.from_dict({"scan": {"views": 4}}).scan.views == 4
    for data, text in [({"scan": {"views": 0}}, "scan.views"), ({"noise": {"model": "laser"}}, "noise.model"),
                       ({"lens": {}}, "unknown section"), ({"camera": {"near_m": 3.0}}, "far_m"),
                       ({"scan": {"radius": 1.0}}, "unknown key")]:
        with pytest.raises(ConfigError, match=text):
            PerceptionConfig.from_dict(data)


# ----------------------------------------------------------------------------- ICP and fusion

def test_icp_recovers_injected_pose_errors() -> None:
    """Known errors on three of four views (0.3-0.4 deg, 1-2 mm): after ICP the views agree with
    each other to a fraction of a millimetre at the bed, where before they were millimetres apart."""
    scene = generate_bed(6, seed=3)
    cfg = PerceptionConfig().replace(scan={"views": 4})
    injected = [np.eye(4), rigid([0.006, 0.0, 0.0], [0.002, 0.0, 0.0]),
                rigid([0.0, -0.005, 0.003], [0.0, 0.0015, -0.001]), rigid([0.0, 0.004, -0.005], [-0.001, -0.002, 0.0])]
    with BedSim(scene) as sim:
        cam = SimulatedDepthCamera(sim, cfg, seed=3)
        reported = arc_poses(cfg.scan, scene.bed)
        frames = capture_scan(cam, [p @ e for p, e in zip(reported, injected, strict=True)], None,
                              np.random.default_rng(0))
    truth = [f.pose for f in frames]
    frames = [replace(f, pose=p) for f, p in zip(frames, reported, strict=True)]
    refined = refine_poses(frames, cfg.scan)
    centre = np.array([0.0, 0.0, 0.04, 1.0])

    def spread(poses: list[np.ndarray]) -> float:
        """Largest disagreement between the views about where the bed centre is (m): each view's
        displacement of it, less their mean (the common offset no registration can see)."""
        e = np.array([(p @ np.linalg.inv(t) @ centre)[:3] for p, t in zip(poses, truth, strict=True)]) - centre[:3]
        return float(np.linalg.norm(e - e.mean(axis=0), axis=1).max())

    before, after = spread(reported), spread(refined)
    assert before > 2e-3
    assert after < 5e-4 and after < before / 5
    # the same frames, the same poses to the last bit (on Open3D's threads they differed by 2.2e-16
    # in some of four tries, and a harvest run amplified that into other picks)
    for _ in range(4):
        again = refine_poses(frames, cfg.scan)
        assert all(np.array_equal(a, b) for a, b in zip(refined, again, strict=True))


def test_vgn_grid_frame_and_values() -> None:
    """One straight-down view of a bare casing: VGN's grid holds (tsdf + 1) / 2 with the surface
    vgn_floor_m above the cube's floor; index order (x, y, z)."""
    bed = Bed()
    cfg = CLEAN.replace(scan={"views": 1, "polar_deg": 0.0})
    with BedSim(Scene(bed, ())) as sim:
        cam = SimulatedDepthCamera(sim, cfg)
        frames = capture_scan(cam, arc_poses(cfg.scan, bed), None, np.random.default_rng(0))
    fused = fuse(frames, [f.pose for f in frames], bed, cfg.fusion)
    g, f = fused.vgn.grid, cfg.fusion
    assert g.shape == (40, 40, 40)
    assert np.allclose(fused.vgn.origin, vgn_origin(bed, f))
    voxel = f.vgn_size_m / f.vgn_resolution
    trunc = f.vgn_trunc_voxels * voxel
    for k in (5, 6, 7, 8):
        signed = (k + 0.5) * voxel - f.vgn_floor_m      # voxel centre above the casing
        assert g[20, 20, k] == pytest.approx((signed / trunc + 1.0) / 2.0, abs=0.01)
    assert np.all(g[:, :, 15:] == 0.0)                   # in front of the truncation band: empty
    # The fused cloud lies on the casing.
    assert abs(np.median(fused.points[:, 2])) < 2e-4


# ----------------------------------------------------------------------------- estimation

def _cap_surface(spec: MushroomSpec, spacing_m: float, rng: np.random.Generator, noise_m: float) -> np.ndarray:
    """Points on a cap's dome and margin band (mushroom/geometry.py's shape), world frame."""
    a, h = spec.cap_diameter / 2.0, spec.cap_height
    b = margin_height(h)
    g = np.arange(-a, a + spacing_m, spacing_m)
    x, y = (v.ravel() for v in np.meshgrid(g, g))
    r = np.hypot(x, y)
    x, y, r = x[r <= a], y[r <= a], r[r <= a]
    R = sphere_radius(spec.cap_diameter, h)
    dome = np.column_stack([x, y, (h - R) + np.sqrt(R * R - r * r)])
    phi = np.arange(0.0, 2 * math.pi, spacing_m / a)
    zb = np.arange(0.0, b, spacing_m)
    pp, zz = (v.ravel() for v in np.meshgrid(phi, zb))
    band = np.column_stack([a * np.cos(pp), a * np.sin(pp), zz])
    local = np.vstack([dome, band])
    assert np.allclose(np.hypot(band[:, 0], band[:, 1]), cap_profile_radius(band[:, 2], spec.cap_diameter, h))
    local[:, 2] += spec.stem_height
    world = Rotation.from_quat(spec.orientation).apply(local) + np.asarray(spec.position)
    return world + rng.normal(0.0, noise_m, world.shape)


def _touching_pair(tall: bool) -> tuple[MushroomSpec, MushroomSpec]:
    a = MushroomSpec(0, (0.0, 0.0, 0.0), tuple(Rotation.from_rotvec([0.05, 0.0, 0.0]).as_quat()),
                     0.046, 0.020, 0.015, 0.038 if tall else 0.030)
    gap = 0.0005
    d = a.cap_base_centre[0] + a.cap_diameter / 2 + 0.020 + gap
    b = MushroomSpec(1, (d, a.cap_base_centre[1], 0.0), (0.0, 0.0, 0.0, 1.0), 0.040, 0.017, 0.013, 0.027)
    return a, b


@pytest.mark.parametrize("tall", [False, True], ids=["similar-heights", "tall-next-to-short"])
def test_two_touching_caps_come_apart(tall: bool) -> None:
    """Two caps 0.5 mm apart (one taller, its margin above the other's dome in the hard case):
    two detections, each on its own cap."""
    rng = np.random.default_rng(4)
    specs = _touching_pair(tall)
    g = np.arange(-0.08, 0.12, 0.0015)
    casing = np.column_stack([*(v.ravel() for v in np.meshgrid(g, g)), np.zeros(g.size**2)])
    points = np.vstack([casing + rng.normal(0, 3e-4, casing.shape),
                        *(_cap_surface(s, 0.0015, rng, 3e-4) for s in specs)])
    cfg = PerceptionConfig().estimate
    plane, _ = fit_casing_plane(points, cfg.plane_threshold_m)
    heights = plane.height(points)
    top = heights > cfg.min_height_m
    labels, _ = split_instances(height_map(points[top, :2], heights[top], cfg.grid_m), cfg)
    assert labels.max() == 2
    dets = estimate_mushrooms(points, cfg)
    assert len(dets) == 2
    for spec in specs:
        d = min(dets, key=lambda d: np.linalg.norm(d.apex - spec.apex))
        assert np.linalg.norm(d.apex - spec.apex) < 1.0e-3
        assert abs(d.cap_diameter - spec.cap_diameter) < 1.0e-3
        assert math.degrees(math.acos(min(1.0, float(d.axis @ spec.axis)))) < 2.0


def test_metrics_match_by_nearest_apex_within_15_mm() -> None:
    specs = tuple(MushroomSpec(i, (0.06 * i, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.045, 0.02, 0.015, 0.03)
                  for i in range(3))
    scene = Scene(Bed(), specs)
    tilt = Rotation.from_rotvec([math.radians(2.0), 0.0, 0.0]).apply([0.0, 0.0, 1.0])
    dets = [Detection(specs[0].apex + np.array([0.003, 0.0, 0.0]), tilt, 0.047, 0.02, 0.9, 500),
            Detection(specs[0].apex + np.array([0.0, 0.006, 0.0]), np.array([0.0, 0.0, 1.0]), 0.045, 0.02, 0.8, 500),
            Detection(specs[1].apex + np.array([0.0, 0.0, 0.004]), np.array([0.0, 0.0, 1.0]), 0.044, 0.02, 0.9, 500),
            Detection(specs[2].apex + np.array([0.016, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 0.045, 0.02, 0.9, 500)]
    ev = evaluate(dets, scene)
    assert ev.recall == pytest.approx(2 / 3) and ev.precision == pytest.approx(2 / 4)
    by_id = {m.mushroom_id: m for m in ev.matches}
    assert by_id[0].apex_error_mm == pytest.approx(3.0) and by_id[0].axis_error_deg == pytest.approx(2.0)
    assert by_id[0].cap_diameter_error_mm == pytest.approx(2.0)
    assert by_id[1].apex_error_mm == pytest.approx(4.0)
    assert in_clusters(specs) == [False, False, False]


# ----------------------------------------------------------------------------- the command

def test_scan_command_writes_the_files(tmp_path: Path) -> None:
    bed = tmp_path / "bed.yaml"
    generate_bed(3, seed=5).save(bed)
    out = tmp_path / "scan"
    from mushroom_harvest.cli import cli  # the command as users get it (with --set and run.json)

    result = CliRunner().invoke(cli, ["scan", "--scene", str(bed), "--views", "3", "--seed", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["cloud.ply", "detections.json", "detections.png",
                                                    "metrics.json", "run.json", "tsdf.npy"]
    dets = json.loads((out / "detections.json").read_text())["mushrooms"]
    assert dets and all(set(d) == {"apex", "axis", "cap_diameter", "score", "ready"} for d in dets)
    assert all(abs(np.linalg.norm(d["axis"]) - 1.0) < 1e-4 for d in dets)
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["times_s"]) == {"render", "icp", "fusion", "estimation"}
    assert np.load(out / "tsdf.npy").shape == (40, 40, 40)
    # Same seed, same result.
    again = scan_scene(generate_bed(3, seed=5), seed=1, views=3).detections
    assert len(again) == len(dets)
    assert np.allclose([d.apex for d in again], [d["apex"] for d in dets], atol=2e-6)


def test_scan_command_bad_scene_is_one_line(tmp_path: Path) -> None:
    cmd = [sys.executable, "-c", "from mushroom_harvest.cli import main; main()", "scan",
           "--scene", str(tmp_path / "none.yaml"), "--out", str(tmp_path / "o")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("error:") and len(proc.stderr.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- acceptance (reduced)

@pytest.mark.slow
def test_reduced_acceptance_on_generated_beds() -> None:
    """Issue 5's acceptance on three generated beds of 8-12 mushrooms with clusters, noise on,
    6 views: recall and precision >= 0.98; apex error median <= 2 mm and p95 <= 5 mm; axis error
    median <= 3 deg; cap diameter error median <= 2 mm; scan to detections under 10 s a bed, as
    CPU time of the process (on a shared machine the wall clock also counts the neighbours' work;
    benchmarks/perception.py reports both)."""
    matches, n_truth, n_det, clustered, totals = [], 0, 0, 0, []
    for n, seed in [(8, 11), (10, 12), (12, 13)]:
        scene = generate_bed(n, seed)
        clustered += sum(in_clusters(scene.mushrooms))
        result = scan_scene(scene, PerceptionConfig(), seed=seed)
        ev = evaluate(result.detections, scene)
        matches += ev.matches
        n_truth += ev.n_mushrooms
        n_det += ev.n_detections
        totals.append(sum(result.cpu_s.values()))
    assert clustered >= 4                                   # the beds do have touching clusters
    assert len(matches) / n_truth >= 0.98 and len(matches) / n_det >= 0.98
    apex = np.array([m.apex_error_mm for m in matches])
    assert np.median(apex) <= 2.0 and np.percentile(apex, 95) <= 5.0
    assert np.median([m.axis_error_deg for m in matches]) <= 3.0
    assert np.median([m.cap_diameter_error_mm for m in matches]) <= 2.0
    assert max(totals) < 10.0, totals

