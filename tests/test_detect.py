"""``mushroom-harvest detect`` (issue 8): a user's own clouds and recordings, in any frame and units.

The bed frame from the data, the uneven-casing surface, outlier removal, the VGN region, the
readers and their one-line errors, and round trips of generated beds through files after a random
rigid transform and millimetre units, checked in the input frame against scan's thresholds."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from PIL import Image
from scipy.spatial.transform import Rotation

from mushroom_harvest.config import ConfigError
from mushroom_harvest.perception import PerceptionConfig
from mushroom_harvest.perception.bedframe import apply, find_bed_frame, fit_casing_surface, invert
from mushroom_harvest.perception.camera import DepthFrame, Intrinsics
from mushroom_harvest.perception.detect import (
    best_region,
    clean_cloud,
    detect,
    detect_cloud,
    detect_cmd,
    neighbour_counts,
)
from mushroom_harvest.perception.estimate import Detection
from mushroom_harvest.perception.fusion import vgn_from_points
from mushroom_harvest.perception.inputs import Cloud, read_cloud, read_recording, write_cloud, write_recording
from mushroom_harvest.perception.metrics import evaluate
from mushroom_harvest.perception.synthetic import moved_frames, moved_spec, random_rigid, raw_cloud, record_scene
from mushroom_harvest.scene import Scene, generate_bed


def _domes(centres: list[tuple[float, float]], radius: float, height: float, spacing: float) -> np.ndarray:
    """Spherical domes of plan radius ``radius`` and rise 0.4 ``radius``, tops ``height`` above
    z = 0: a cheap stand-in for caps."""
    rise = 0.4 * radius
    big_r = (radius**2 + rise**2) / (2.0 * rise)
    g = np.arange(-radius, radius + spacing, spacing)
    x, y = (v.ravel() for v in np.meshgrid(g, g))
    r = np.hypot(x, y)
    x, y, r = x[r <= radius], y[r <= radius], r[r <= radius]
    z = height - big_r + np.sqrt(big_r**2 - r**2)
    return np.vstack([np.column_stack([x + cx, y + cy, z]) for cx, cy in centres])


def _casing(half: float, spacing: float, rng: np.random.Generator, noise: float = 3e-4) -> np.ndarray:
    g = np.arange(-half, half, spacing)
    x, y = (v.ravel() for v in np.meshgrid(g, g))
    return np.column_stack([x, y, rng.normal(0.0, noise, x.size)])


# ----------------------------------------------------------------------------- bed frame

@pytest.mark.parametrize("flip", [False, True], ids=["caps-on-+z", "caps-on--z"])
def test_bed_frame_from_the_data_in_a_random_frame(flip: bool) -> None:
    """A casing with caps on one side, moved by a random rigid transform (a flip included): the
    bed frame puts the casing at z = 0 and the caps above it, and its normal is the true up."""
    rng = np.random.default_rng(1)
    caps = _domes([(0.05, 0.02), (-0.06, -0.04), (0.0, 0.08)], 0.01, 0.04, 0.0015)
    world = np.vstack([_casing(0.15, 0.002, rng), caps])
    t = random_rigid(rng, 0.5)
    if flip:   # the same scene seen with its caps pointing along the input's -z
        t = t @ np.diag([1.0, -1.0, -1.0, 1.0])
    cfg = PerceptionConfig().estimate
    frame = find_bed_frame(apply(t, world), cfg.plane_threshold_m, cfg.min_height_m, seed=0)
    assert frame.up_from == "points"
    up_true = t[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert math.degrees(math.acos(min(1.0, float(frame.plane_input.normal @ up_true)))) < 0.2
    bed = frame.to_bed(apply(t, world))
    n_casing = len(world) - len(caps)
    assert np.median(np.abs(bed[:n_casing, 2])) < 5e-4
    assert np.all(bed[n_casing:, 2] > 0.02)
    assert np.allclose(frame.T_input_bed @ frame.T_bed_input, np.eye(4), atol=1e-12)
    # Cameras decide when there are poses: cameras on the caps' side give the same up.
    cams = [apply(t, np.array([[0.0, 0.0, 0.4]]))[0]]
    again = find_bed_frame(apply(t, world), cfg.plane_threshold_m, cfg.min_height_m, camera_centres=cams)
    assert again.up_from == "cameras" and float(again.plane_input.normal @ up_true) > 0.999


def test_an_input_already_in_a_bed_frame_comes_back_unchanged() -> None:
    rng = np.random.default_rng(2)
    world = np.vstack([_casing(0.15, 0.002, rng), _domes([(0.03, 0.0)], 0.01, 0.04, 0.0015)])
    cfg = PerceptionConfig().estimate
    frame = find_bed_frame(world, cfg.plane_threshold_m, cfg.min_height_m)
    assert np.allclose(frame.T_input_bed[:3, :3], np.eye(3), atol=2e-3)
    assert np.abs(frame.T_input_bed[:3, 3]).max() < 3e-3


def test_uneven_casing_surface_is_recovered_under_the_caps() -> None:
    """A tilted, wavy casing (+-3 mm) with caps and stems on it: the gridded surface matches it
    within 0.6 mm everywhere, under the caps too, where the plane z = 0 is off by up to 3.9 mm."""
    rng = np.random.default_rng(3)

    def casing_z(xy: np.ndarray) -> np.ndarray:
        return 0.004 * xy[:, 0] / 0.3 + 0.003 * np.sin(2 * np.pi * xy[:, 0] / 0.25) * np.cos(2 * np.pi * xy[:, 1] / 0.3)

    casing = _casing(0.15, 0.002, rng)
    centres = [(0.05, 0.02), (-0.06, -0.04), (0.0, 0.08), (-0.1, 0.1)]
    under = np.zeros(len(casing), dtype=bool)
    for c in centres:   # the casing under a cap is not seen
        under |= np.linalg.norm(casing[:, :2] - c, axis=1) < 0.022
    casing = casing[~under]
    casing[:, 2] += casing_z(casing[:, :2])
    stems = np.vstack([np.column_stack([c[0] + 0.006 * np.cos(p), c[1] + 0.006 * np.sin(p), z])
                       for c in centres for p, z in zip(rng.uniform(0, 2 * np.pi, 200), rng.uniform(0, 0.03, 200),
                                                         strict=True)])
    caps = _domes(centres, 0.02, 0.05, 0.0015)
    pts = np.vstack([casing, stems, caps])
    surf = fit_casing_surface(pts, 0.015, 0.008, 0.003)
    g = np.column_stack([v.ravel() for v in np.meshgrid(np.linspace(-0.14, 0.14, 30), np.linspace(-0.14, 0.14, 30))])
    err = surf.surface(g) - casing_z(g)
    assert np.abs(err).max() < 6e-4
    assert np.abs(casing_z(g)).max() > 3.5e-3


def test_outliers_are_removed_and_the_surface_kept() -> None:
    rng = np.random.default_rng(4)
    surface = _casing(0.1, 0.0015, rng)
    outliers = rng.uniform([-0.12, -0.12, -0.1], [0.12, 0.12, 0.3], (500, 3))
    counts = neighbour_counts(np.vstack([surface, outliers]), 0.005)
    assert counts[: len(surface)].min() >= 6 * 4   # a 15 mm cube of a 1.5 mm grid holds ~100
    cfg = PerceptionConfig()
    pts, _, removed = clean_cloud(np.vstack([surface, outliers]), None, cfg)
    # Every outlier is gone but those within the 3 x 3 x 3 cells (15 mm) of the surface, ~5% of 500.
    assert np.all(np.abs(pts[:, 2]) < 0.016)
    assert removed >= 450 and len(pts) >= 0.995 * len(surface)


def test_best_region_holds_the_most_detections() -> None:
    """On a 60 cm bed, the VGN cube goes where three caps are rather than one, and every cap it
    claims lies wholly inside it."""
    def det(x: float, y: float, score: float = 0.9) -> Detection:
        return Detection(np.array([x, y, 0.06]), np.array([0.0, 0.0, 1.0]), 0.045, 0.02, score, 500)

    dets = [det(-0.22, -0.2), det(0.12, 0.15), det(0.2, 0.05), det(0.05, 0.22)]
    centre, inside = best_region(dets, np.array([-0.3, -0.3]), np.array([0.3, 0.3]), 0.30)
    assert inside == [1, 2, 3]
    for i in inside:
        assert np.all(np.abs(dets[i].apex[:2] - centre) <= 0.15 - dets[i].cap_diameter / 2)
    small, inside = best_region(dets[:1], np.array([-0.1, -0.1]), np.array([0.12, 0.1]), 0.30)
    assert np.allclose(small, [0.01, 0.0])   # a bed that fits: the cube centred on it


def test_vgn_grid_from_points_matches_the_signed_distance() -> None:
    """A flat casing at z = 0: VGN's values are (d / trunc + 1) / 2 with d the signed height of the
    voxel centre, 0 beyond the truncation band, as fusion's grid from depth images."""
    rng = np.random.default_rng(5)
    cfg = PerceptionConfig().fusion
    origin = np.array([-0.15, -0.15, -cfg.vgn_floor_m])
    g = vgn_from_points(_casing(0.2, 0.0015, rng, noise=0.0), origin, cfg).grid
    voxel = cfg.vgn_size_m / cfg.vgn_resolution
    trunc = cfg.vgn_trunc_voxels * voxel
    for k in (4, 5, 6, 7, 8, 9):
        signed = (k + 0.5) * voxel - cfg.vgn_floor_m
        want = (signed / trunc + 1.0) / 2.0 if abs(signed) / trunc < 0.98 else 0.0
        assert g[20, 20, k] == pytest.approx(want, abs=0.01)
    assert np.all(g[:, :, 15:] == 0.0) and np.all(g[:, :, :2] == 0.0)


# ----------------------------------------------------------------------------- readers

def _frame(depth: float = 0.45, w: int = 64, h: int = 48) -> DepthFrame:
    k = Intrinsics(w, h, 50.0, 50.0, (w - 1) / 2, (h - 1) / 2)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix()
    pose[:3, 3] = [0.01, 0.02, depth]
    z = np.full((h, w), depth, dtype=np.float32)
    z[5, 7] = 0.0
    return DepthFrame(z, k, pose)


@pytest.mark.parametrize("fmt", ["png", "npy"])
def test_recording_round_trip_through_files(tmp_path: Path, fmt: str) -> None:
    frames = [_frame(0.45), _frame(0.512)]
    write_recording(tmp_path, frames, units="mm", fmt=fmt)
    data = yaml.safe_load((tmp_path / "recording.yaml").read_text())
    assert data["frames"][0]["pose"][2][3] == pytest.approx(450.0)            # written in mm
    rec = read_recording(tmp_path, "mm")
    for a, b in zip(frames, rec.frames, strict=True):
        assert np.allclose(a.pose, b.pose, atol=1e-12)                       # read back in metres
        assert np.allclose(a.depth_m, b.depth_m, atol=1e-7)
        assert b.intrinsics == a.intrinsics
    if fmt == "png":
        with Image.open(tmp_path / "depth/000000.png") as img:
            assert img.mode in ("I;16", "I") and np.asarray(img)[0, 0] == 450


def test_open3d_and_realsense_intrinsics(tmp_path: Path) -> None:
    """Open3D's RealSense export (intrinsic.json, depth_scale in counts per metre) and RealSense's
    key names read as the same intrinsics."""
    write_recording(tmp_path, [_frame()], fmt="png", depth_unit_m=0.0001)
    data = yaml.safe_load((tmp_path / "recording.yaml").read_text())
    (tmp_path / "intrinsic.json").write_text(json.dumps(
        {"width": 64, "height": 48, "intrinsic_matrix": [50.0, 0, 0, 0, 50.0, 0, 31.5, 23.5, 1],
         "depth_scale": 10000.0}))
    o3d_style = {"intrinsics": "intrinsic.json", "frames": data["frames"]}
    (tmp_path / "recording.yaml").write_text(yaml.safe_dump(o3d_style))
    a = read_recording(tmp_path).frames[0]
    rs_style = {"intrinsics": {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "ppx": 31.5, "ppy": 23.5,
                               "model": "brown_conrady", "coeffs": [0, 0, 0, 0, 0]},
                "depth_unit_m": 0.0001, "frames": data["frames"]}
    (tmp_path / "recording.yaml").write_text(yaml.safe_dump(rs_style))
    b = read_recording(tmp_path).frames[0]
    assert a.intrinsics == b.intrinsics == _frame().intrinsics
    assert np.allclose(a.depth_m, _frame().depth_m, atol=1e-6) and np.allclose(a.depth_m, b.depth_m)


def _bad_inputs(tmp: Path) -> list[tuple[str, str, str]]:
    """(path, units, expected message part) for every kind of bad input."""
    cases = []
    (tmp / "garbage.ply").write_bytes(b"\x00\x01not a ply at all")
    cases.append(("garbage.ply", "m", "not a PLY file"))
    (tmp / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                                   "property float z\nend_header\n")
    cases.append(("empty.ply", "m", "no points"))
    line = np.column_stack([np.linspace(0, 0.3, 500)] * 3)
    write_cloud(tmp / "line.ply", line)
    cases.append(("line.ply", "m", "lie on a line"))
    rng = np.random.default_rng(0)
    write_cloud(tmp / "mm.pcd", _casing(0.15, 0.003, rng), units="mm")
    cases.append(("mm.pcd", "m", "use --units mm"))
    (tmp / "cloud.xyz").write_text("0 0 0\n")
    cases.append(("cloud.xyz", "m", "unsupported"))
    (tmp / "norec").mkdir()
    cases.append(("norec", "m", "no recording.yaml"))
    for name, edit, text in [
        ("size", lambda d: d["intrinsics"].update(width=640), "image is 64 x 48 px but the intrinsics say 640 x 48"),
        ("rigid", lambda d: d["frames"][0]["pose"][0].__setitem__(0, 2.0), "not a rotation"),
        ("nopose", lambda d: d["frames"][1].pop("pose"), "one pose per image"),
        ("coeffs", lambda d: d["intrinsics"].update(coeffs=[0.1, 0, 0, 0, 0]), "undistort"),
        ("centre", lambda d: d["intrinsics"].update(cx=500.0), "principal point"),
        ("units", lambda d: [f["pose"][2].__setitem__(3, 450.0 * (i + 1)) for i, f in enumerate(d["frames"])],
         "are the pose translations in the --units"),
    ]:
        folder = tmp / name
        write_recording(folder, [_frame(0.45), _frame(0.5), _frame(0.55)])
        data = yaml.safe_load((folder / "recording.yaml").read_text())
        edit(data)
        (folder / "recording.yaml").write_text(yaml.safe_dump(data))
        cases.append((name, "m", text))
    folder = tmp / "eightbit"
    write_recording(folder, [_frame()])
    Image.fromarray(np.full((48, 64), 45, dtype=np.uint8)).save(folder / "depth/000000.png")
    cases.append(("eightbit", "m", "16-bit"))
    return cases


def test_bad_inputs_are_one_line_errors(tmp_path: Path) -> None:
    for name, units, text in _bad_inputs(tmp_path):
        with pytest.raises(ConfigError, match=text.replace("(", r"\(").replace(")", r"\)")) as info:
            detect(tmp_path / name, units)
        assert "\n" not in str(info.value) and str(tmp_path / name) in str(info.value), name
    with pytest.raises(ConfigError, match="--units"):
        read_cloud(tmp_path / "line.ply", units="inch")


def test_the_command_reports_bad_input_in_one_line_with_exit_code_2(tmp_path: Path) -> None:
    (tmp_path / "bad.pcd").write_text("nonsense\n")
    cmd = [sys.executable, "-c", "from mushroom_harvest.cli import main; main()", "detect", str(tmp_path / "bad.pcd"),
           "--out", str(tmp_path / "o")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    err = proc.stderr.strip()
    assert err.startswith("error:") and len(err.splitlines()) == 1 and "not a PCD file" in err


def test_a_bare_casing_gives_no_detections(tmp_path: Path) -> None:
    rng = np.random.default_rng(6)
    result = detect_cloud(Cloud(_casing(0.15, 0.0015, rng), None, 0), seed=0)
    assert result.detections == [] and result.detections_input == []
    assert result.fusion.vgn.grid.shape == (40, 40, 40) and result.fusion.vgn.grid.max() > 0


# ----------------------------------------------------------------------------- round trips

def _in_input_frame_errors(dets: list[dict], scene: Scene, t: np.ndarray) -> tuple[float, list[float], list[float],
                                                                                     list[float]]:
    """Recall and apex (mm) / axis (deg) / diameter (mm) errors of input-frame detections
    against the truth moved by ``t``, matched within 15 mm."""
    truth = [moved_spec(m, t) for m in scene.mushrooms]
    apex = np.array([d["apex"] for d in dets])
    errs, axes, diam, hit = [], [], [], 0
    for m in truth:
        dist = np.linalg.norm(apex - m.apex, axis=1)
        j = int(np.argmin(dist))
        if dist[j] < 0.015:
            hit += 1
            errs.append(1e3 * float(dist[j]))
            axes.append(math.degrees(math.acos(min(1.0, float(np.dot(dets[j]["axis"], m.axis))))))
            diam.append(1e3 * abs(dets[j]["cap_diameter"] - m.cap_diameter))
    return hit / len(truth), errs, axes, diam


@pytest.mark.slow
def test_cloud_round_trip_through_a_random_transform_in_millimetres(tmp_path: Path) -> None:
    """A generated bed's registered multi-view cloud (camera noise on), moved by a random rigid
    transform and written in millimetres: ``detect --units mm`` gives the detections in that frame
    (metres), the bed frame's transform maps its detections onto them, and the casing normal is
    the moved up."""
    scene = generate_bed(8, 41)
    frames = record_scene(scene, PerceptionConfig(), 41)
    t = random_rigid(np.random.default_rng(41), 1.0)
    ply = tmp_path / "bed.ply"
    write_cloud(ply, apply(t, raw_cloud(frames, registered=True)), units="mm")
    out = tmp_path / "out"
    from mushroom_harvest.cli import cli  # the command as users get it (with --set and run.json)

    result = CliRunner().invoke(cli, ["detect", str(ply), "--units", "mm", "--out", str(out)])
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "detections.json").read_text())
    assert sorted(p.name for p in out.iterdir()) == ["cloud.ply", "detections.json", "detections.png", "run.json",
                                                    "tsdf.json", "tsdf.npy"]
    dets = doc["mushrooms"]
    assert all(set(d) == {"id", "apex", "axis", "cap_diameter", "score", "ready"} for d in dets)
    recall, apex, axis, diam = _in_input_frame_errors(dets, scene, t)
    assert recall == 1.0 and len(dets) == len(scene.mushrooms)
    assert np.median(apex) <= 2.0 and np.percentile(apex, 95) <= 5.0
    assert np.median(axis) <= 3.0 and np.median(diam) <= 2.0
    t_ib = np.array(doc["bed_frame"]["T_input_bed"])
    bed = doc["bed_frame"]["mushrooms"]
    assert np.allclose(apply(t_ib, np.array([d["apex"] for d in bed])), [d["apex"] for d in dets], atol=2e-6)
    assert np.allclose(np.array([d["axis"] for d in bed]) @ t_ib[:3, :3].T, [d["axis"] for d in dets], atol=2e-5)
    assert float(np.dot(doc["casing_plane_input"]["normal"], t[:3, 2])) > math.cos(math.radians(0.3))
    assert all(b["apex"][2] > 0.02 for b in bed)                   # bed frame: caps above the casing
    grid = np.load(out / "tsdf.npy")
    assert grid.shape == (40, 40, 40)
    tsdf = json.loads((out / "tsdf.json").read_text())
    lo, size = np.array(tsdf["origin_m"]), tsdf["voxel_m"] * 40
    for i in tsdf["detections_inside"]:             # caps claimed by the cube lie inside it
        a, r = np.array(bed[i]["apex"]), bed[i]["cap_diameter"] / 2
        assert np.all(a[:2] - r >= lo[:2]) and np.all(a[:2] + r <= lo[:2] + size)
    assert len(tsdf["detections_inside"]) >= len(dets) - 2
    k_casing = int((0.0 - lo[2]) / tsdf["voxel_m"])  # the casing's layer holds the surface, ~0.5
    assert abs(float(np.median(grid[5:35, 5:35, k_casing][grid[5:35, 5:35, k_casing] > 0])) - 0.5) < 0.15
    assert doc["processing"]["n_read"] > 500_000 and doc["processing"]["peak_rss_mb"] > 0


@pytest.mark.slow
def test_recordings_in_a_random_frame_meet_scans_thresholds(tmp_path: Path) -> None:
    """Issue 8's acceptance, reduced: two generated beds with clusters rendered to recordings (noise
    model, kinematic pose errors), moved by random rigid transforms, written with millimetre poses
    (16-bit PNG mm depth for one, .npy metres for the other): in the input frame, scan's thresholds
    (recall and precision >= 0.98, apex median <= 2 mm and p95 <= 5 mm, axis median <= 3 deg, cap
    diameter median <= 2 mm). Then a recording whose frame 1 carries frame 4's pose (a pose logged
    twice) is refused in one line naming it (smaller pose errors, a few centimetres, ICP takes out)."""
    cfg = PerceptionConfig()
    apex, axis, diam, n_truth, n_hit, n_det = [], [], [], 0, 0, 0
    for (n, seed), fmt in zip([(9, 51), (11, 52)], ["png", "npy"], strict=True):
        scene = generate_bed(n, seed)
        frames = record_scene(scene, cfg, seed)
        t = random_rigid(np.random.default_rng(seed), 1.0)
        folder = tmp_path / f"rec{seed}"
        write_recording(folder, moved_frames(frames, t), units="mm", fmt=fmt)
        tt = t.copy()
        tt[:3, 3] *= 1000.0
        (tmp_path / "T.json").write_text(json.dumps(tt.tolist()))
        scene.save(tmp_path / "bed.yaml")
        out = tmp_path / f"out{seed}"
        args = [str(folder), "--units", "mm", "--out", str(out), "--truth", str(tmp_path / "bed.yaml"),
                "--truth-transform", str(tmp_path / "T.json")]
        res = CliRunner().invoke(detect_cmd, args)
        assert res.exit_code == 0, res.output
        dets = json.loads((out / "detections.json").read_text())["mushrooms"]
        recall, a, x, d = _in_input_frame_errors(dets, scene, t)
        n_truth += n
        n_hit += round(recall * n)
        n_det += len(dets)
        apex += a
        axis += x
        diam += d
        metrics = json.loads((out / "metrics.json").read_text())   # the command's own evaluation agrees
        assert metrics["n_matched"] == round(recall * n)
        assert metrics["apex_error_mm"]["median"] == pytest.approx(float(np.median(a)), abs=1e-3)
    assert n_hit / n_truth >= 0.98 and n_hit / n_det >= 0.98
    assert np.median(apex) <= 2.0 and np.percentile(apex, 95) <= 5.0
    assert np.median(axis) <= 3.0 and np.median(diam) <= 2.0
    # A pose logged twice: that frame is named.
    data = yaml.safe_load((folder / "recording.yaml").read_text())
    data["frames"][1]["pose"] = data["frames"][4]["pose"]
    (folder / "recording.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"000001\.npy: this view disagrees with the others"):
        detect(folder, "mm", cfg)


def test_evaluate_in_the_truth_frame_equals_the_input_frame() -> None:
    """The command compares in the truth's frame; a rigid map leaves the errors as they are."""
    scene = generate_bed(4, 7)
    t = random_rigid(np.random.default_rng(7), 1.0)
    rng = np.random.default_rng(8)
    dets = [Detection(m.apex + rng.normal(0, 0.001, 3), m.axis, m.cap_diameter + 0.001, m.cap_height, 0.9, 300)
            for m in scene.mushrooms]
    moved = [Detection(apply(t, d.apex[None])[0], t[:3, :3] @ d.axis, d.cap_diameter, d.cap_height, d.score,
                       d.n_points) for d in dets]
    back = [Detection(apply(invert(t), d.apex[None])[0], t[:3, :3].T @ d.axis, d.cap_diameter, d.cap_height,
                      d.score, d.n_points) for d in moved]
    a, b = evaluate(dets, scene), evaluate(back, scene)
    assert [m.apex_error_mm for m in a.matches] == pytest.approx([m.apex_error_mm for m in b.matches], abs=1e-9)
