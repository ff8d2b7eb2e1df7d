"""Rerun recordings (issue "See a harvest in 3D"): what ``report/recording.py`` writes, read back with
Rerun's own reader (``rerun.chunk.RrdReader``), and the ``--rerun`` option of the commands."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from mushroom_harvest.config import Config
from mushroom_harvest.scene import generate_bed, single_mushroom_scene

rr = pytest.importorskip("rerun")

from mushroom_harvest.report.recording import (  # noqa: E402
    TIMELINE,
    Recording,
    check_rrd_path,
    summarize,
    tsdf_zero_crossing,
)

SMALL = Config().replace(mppi={"samples": 8, "horizon": 6, "time_limit_s": 0.1})


def _values(path: Path, entity: str, component: str) -> list[np.ndarray]:
    """Every row of ``component`` (e.g. ``Points3D:positions``) at ``entity``, through Rerun's reader,
    flattened to (n, 3) arrays (one per row)."""
    from rerun.chunk import RrdReader

    rows = []
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        for cell in batch.column(component):
            a = cell.values
            while not pa.types.is_primitive(a.type):
                a = a.flatten()
            rows.append(np.asarray(a.to_numpy(zero_copy_only=False)).reshape(-1, 3))
    return rows


@pytest.fixture(scope="module")
def scan():
    """A three-view scan of a three-mushroom bed (seconds)."""
    from mushroom_harvest.perception.perceive import scan_scene

    scene = generate_bed(3, seed=5)
    return scene, scan_scene(scene, seed=1, views=3)


def test_a_scan_recording_holds_the_cloud_the_tsdf_surface_and_every_detection(tmp_path: Path, scan) -> None:
    scene, result = scan
    path = tmp_path / "scan.rrd"
    with Recording(path, name="scan") as rec:
        rec.log_scene(scene)
        rec.log_perception(result)
    s = summarize(path)
    expected = {"/world/scan/cloud", "/world/scan/normals", "/world/scan/tsdf_surface", "/world/scan/tsdf_volume",
                "/world/detections/apex", "/world/detections/axis", "/world/detections/cap",
                "/world/bed/tray", "/world/bed/mushrooms", "/world/scan/views/0", "/world/scan/views/2"}
    assert expected <= s.entities and expected <= s.static
    assert s.blueprints == 1 and TIMELINE not in s.times_s   # a scan has no simulated time
    cloud = _values(path, "/world/scan/cloud", "Points3D:positions")
    assert len(cloud) == 1 and len(cloud[0]) == len(result.fusion.points)
    np.testing.assert_allclose(cloud[0], result.fusion.points, atol=1e-6)
    apex = _values(path, "/world/detections/apex", "Points3D:positions")[0]
    assert len(result.detections) == 3
    np.testing.assert_allclose(apex, [d.apex for d in result.detections], atol=1e-6)
    # each cap rim: a circle of the cap diameter about the axis
    rims = _values(path, "/world/detections/cap", "LineStrips3D:strips")[0].reshape(len(result.detections), -1, 3)
    for d, rim in zip(result.detections, rims, strict=True):
        centre = rim[:-1].mean(axis=0)
        assert np.linalg.norm(rim - centre, axis=1) == pytest.approx(d.cap_diameter / 2.0, rel=1e-4)
        assert np.abs((rim - centre) @ d.axis).max() < 1e-6
    # the TSDF's zero crossing lies on the fused surface
    surface = tsdf_zero_crossing(result.fusion.vgn)
    assert len(surface) > 100
    from scipy.spatial import cKDTree

    gap, _ = cKDTree(result.fusion.points).query(surface)
    assert np.median(gap) < result.fusion.vgn.voxel_m


def test_a_grasp_recording_shows_every_open_hand_and_the_chosen_one(tmp_path: Path, scan) -> None:
    from mushroom_harvest.grasping import make_detector, select_target

    _, result = scan
    grasps = make_detector("analytic", None, Config()).detect(result.fusion, result.detections)
    sel = select_target(grasps, result.detections)
    assert grasps and sel is not None
    path = tmp_path / "grasp.rrd"
    with Recording(path) as rec:
        rec.log_perception(result)
        rec.log_grasps(grasps, sel, result.detections)
    assert {"/world/grasps/candidates", "/world/grasps/chosen", "/world/grasps/target"} <= summarize(path).entities
    hands = _values(path, "/world/grasps/candidates", "LineStrips3D:strips")[0].reshape(len(grasps), 4, 3)
    for g, hand in zip(grasps, hands, strict=True):
        assert np.linalg.norm(hand[0] - hand[3]) == pytest.approx(g.width, rel=1e-5)   # the opening
        assert (hand[0] + hand[3]) / 2.0 - g.position == pytest.approx(0.01 * g.approach, abs=1e-6)
    chosen = _values(path, "/world/grasps/chosen", "LineStrips3D:strips")[0]
    np.testing.assert_allclose(chosen.mean(axis=0), hands[sel.grasp_index].mean(axis=0), atol=1e-6)


def test_recording_the_samples_keeps_a_few_rollouts_per_update_and_changes_nothing_else() -> None:
    from mushroom_harvest.planning.planner import plan_uprooting
    from mushroom_harvest.task import TCP

    plain = plan_uprooting(single_mushroom_scene(), 0, SMALL, seed=0, workers=1)
    seen = plan_uprooting(single_mushroom_scene(), 0, SMALL, seed=0, workers=1, record_samples=True)
    assert plain.log.samples == []
    np.testing.assert_array_equal(plain.log.array(), seen.log.array())
    assert len(seen.log.samples) == len(seen.log.actions) == seen.updates
    q = seen.log.array()
    for k, s in enumerate(seen.log.samples):
        assert s.t_s == pytest.approx(seen.log.t_s[k])
        assert s.tcp.shape == (8, 7, 3) and len(s.cost) == 8    # K = 8 <= 16: all of them, T + 1 points
        np.testing.assert_allclose(s.tcp[:, 0], np.broadcast_to(q[k, TCP], (8, 3)), atol=1e-6)
        assert s.cost[s.best] == pytest.approx(seen.log.best_cost[k]) == np.min(s.cost)


def test_a_subsample_of_many_rollouts_keeps_the_mean_and_the_best() -> None:
    from mushroom_harvest.planning.planner import MAX_RECORDED_SAMPLES, sample_record
    from mushroom_harvest.task import QUANTITY_NAMES

    rng = np.random.default_rng(0)
    q = rng.normal(size=(60, 20, len(QUANTITY_NAMES)))
    cost = rng.normal(size=60)
    cost[37] = -10.0
    s = sample_record(0.3, np.zeros(3), q, cost, 37)
    assert len(s.index) <= MAX_RECORDED_SAMPLES and 0 in s.index and s.index[s.best] == 37
    assert s.tcp.shape == (len(s.index), 21, 3) and s.cost[s.best] == -10.0


def test_a_plan_recording_puts_the_master_and_its_samples_on_sim_time(tmp_path: Path) -> None:
    from mushroom_harvest.planning.planner import plan_uprooting
    from mushroom_harvest.task import COST_TERMS

    result = plan_uprooting(single_mushroom_scene(), 0, SMALL, seed=0, workers=1, record_samples=True)
    path = tmp_path / "plan.rrd"
    with Recording(path) as rec:
        rec.log_scene(single_mushroom_scene())
        rec.log_plan(result)
    s = summarize(path)
    end = result.log.t_s[-1]
    assert end == pytest.approx(SMALL.mppi.time_limit_s)
    for entity in ("/world/plan/tcp", "/world/plan/cap", "/world/plan/hand", "/plots/grip/grip_N",
                   "/plots/stress/von_mises_Pa", "/plots/stress/axial_Pa", "/plots/stress/bending_Pa",
                   "/plots/stress/torsion_Pa", "/plots/cost/total",
                   *(f"/plots/cost/{t.name}" for t in COST_TERMS)):
        assert s.times_s[TIMELINE][entity] == pytest.approx((0.0, end)), entity
    # one set of sampled paths per update, at the update's time (the last one a step before the end)
    assert s.times_s[TIMELINE]["/world/plan/samples"] == pytest.approx((0.0, result.log.t_s[-2]))
    assert len(_values(path, "/world/plan/samples", "LineStrips3D:strips")) == result.updates
    assert {"/world/plan/tcp_path", "/world/plan/cap_path", "/world/plan/waypoints"} <= s.static
    assert s.time_range() == pytest.approx((0.0, end))
    tcp = np.vstack(_values(path, "/world/plan/tcp", "Points3D:positions"))
    np.testing.assert_allclose(tcp, result.log.array()[:, :3], atol=1e-6)


def test_bodies_and_scalars_for_the_harvest_loop(tmp_path: Path) -> None:
    from mushroom_harvest.pose import Pose

    path = tmp_path / "bodies.rrd"
    turn = np.eye(4)
    turn[:3, 3] = [0.1, 0.0, 0.2]
    with Recording(path) as rec:
        for t in (0.0, 0.5, 2.25):
            rec.log_bodies(t, {"hand": Pose.of([0.0, 0.0, 0.3 - 0.1 * t]), "camera": turn,
                               "mushroom 3": (0.05, 0.0, 0.04), "cap": ((0.0, 0.0, 0.05), (0.0, 0.0, 0.0, 1.0))})
            rec.log_scalar("plots/harvest/picked", t, t > 1.0)
    s = summarize(path)
    for entity in ("/world/bodies/hand", "/world/bodies/camera", "/world/bodies/cap", "/plots/harvest/picked"):
        assert s.times_s[TIMELINE][entity] == pytest.approx((0.0, 2.25))
    assert any(e.startswith("/world/bodies/mushroom") for e in s.entities)
    assert s.time_range(prefix="/world/bodies") == pytest.approx((0.0, 2.25))


def test_a_recording_path_must_end_in_rrd(tmp_path: Path) -> None:
    from mushroom_harvest.config import ConfigError

    assert check_rrd_path(tmp_path / "a.rrd") == tmp_path / "a.rrd"
    with pytest.raises(ConfigError, match=r"\.rrd"):
        check_rrd_path(tmp_path / "a.mp4")


def test_writing_a_recording_starts_no_analytics_nor_tracing(tmp_path: Path) -> None:
    """A fresh home: Rerun would save its analytics config there the first time its analytics
    start; tracing stays off even where the environment asks for it."""
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XDG_", "RERUN", "CI"))}
    env.update(HOME=str(home), TELEMETRY_ENABLED="true")
    code = ("import os; from mushroom_harvest.report.recording import Recording\n"
            f"with Recording({str(tmp_path / 'x.rrd')!r}) as rec: rec.log_scalar('plots/a/b', 0.1, 1.0)\n"
            "print(os.environ['TELEMETRY_ENABLED'])")
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "false"
    assert (tmp_path / "x.rrd").stat().st_size > 0
    assert not [p for p in home.rglob("*") if "rerun" in p.name.lower()]


def test_scan_command_writes_a_recording_with_the_cloud_and_the_detections(tmp_path: Path) -> None:
    bed = tmp_path / "bed.yaml"
    generate_bed(2, seed=5).save(bed)
    out = tmp_path / "scan"
    rrd = out / "scan.rrd"
    cmd = [sys.executable, "-m", "mushroom_harvest.cli", "scan", "--scene", str(bed), "--out", str(out),
           "--rerun", str(rrd), "--set", "perception.scan.views=3"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {rrd}" in proc.stdout
    s = summarize(rrd)
    assert {"/world/scan/cloud", "/world/detections/apex", "/world/detections/axis", "/world/detections/cap",
            "/world/scan/views/2"} <= s.entities
    assert "/world/scan/views/3" not in s.entities   # --set reached the scan: three views
    bad = subprocess.run([*cmd[:-4], "--rerun", str(tmp_path / "scan.mp4")], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and bad.stderr.strip().startswith("error:") and ".rrd" in bad.stderr


def test_detect_command_records_in_the_bed_frame_with_the_truth(tmp_path: Path, scan) -> None:
    import open3d as o3d
    from click.testing import CliRunner

    from mushroom_harvest.perception.detect import detect_cmd

    scene, result = scan
    ply, bed = tmp_path / "cloud.ply", tmp_path / "bed.yaml"
    o3d.io.write_point_cloud(str(ply), result.fusion.point_cloud())
    scene.save(bed)
    rrd = tmp_path / "detect.rrd"
    res = CliRunner().invoke(detect_cmd, [str(ply), "--out", str(tmp_path / "out"), "--no-plot", "--truth", str(bed),
                                          "--rerun", str(rrd)])
    assert res.exit_code == 0, res.output
    s = summarize(rrd)
    assert {"/world/scan/cloud", "/world/scan/tsdf_surface", "/world/detections/apex", "/world/detections/cap",
            "/world/bed/mushrooms"} <= s.entities
    assert "/world/bed/tray" not in s.entities   # the bed file's tray is not in the bed frame found


def test_plan_command_records_the_sampled_paths(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from mushroom_harvest.cli import cli

    rrd = tmp_path / "plan.rrd"
    res = CliRunner().invoke(cli, ["plan", "--out", str(tmp_path / "out"), "--workers", "1", "--rerun", str(rrd),
                                   "--set", "mppi.samples=8", "--set", "mppi.horizon=6",
                                   "--set", "mppi.time_limit_s=0.1"])
    assert res.exit_code == 0, res.output
    s = summarize(rrd)
    assert {"/world/plan/samples", "/world/plan/best_sample", "/world/plan/tcp", "/plots/cost/total"} <= s.entities
    assert s.time_range() == pytest.approx((0.0, 0.1))
    assert (tmp_path / "out" / "plan.json").exists()


def test_grasp_command_records_the_grasps_and_the_target(tmp_path: Path, scan, monkeypatch) -> None:
    from click.testing import CliRunner

    from mushroom_harvest.grasping.commands import grasp_cmd
    from mushroom_harvest.perception import perceive

    scene, result = scan
    monkeypatch.setattr(perceive, "scan_scene", lambda *_a, **_k: result)   # the fixture's scan: seconds saved
    bed, rrd = tmp_path / "bed.yaml", tmp_path / "grasp.rrd"
    scene.save(bed)
    res = CliRunner().invoke(grasp_cmd, ["--scene", str(bed), "--out", str(tmp_path / "out"), "--rerun", str(rrd)])
    assert res.exit_code == 0, res.output
    assert {"/world/scan/cloud", "/world/detections/apex", "/world/grasps/candidates", "/world/grasps/chosen",
            "/world/grasps/target", "/world/bed/mushrooms"} <= summarize(rrd).entities
