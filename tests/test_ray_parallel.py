"""Issue 16, part 4: ``eval`` (one task per bed) and ``abtest`` (one per seed and case) on Ray give
the same summary as a local run with the same seeds; a bad ``--ray`` is one line, exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from mushroom_harvest.cli import cli

#: Keys measured on the wall clock, at any depth: they differ between any two runs, Ray or not
#: (a plan's ``planning_wall_s``, ``real_time_factor`` = simulated / wall time and ``timing_s``
#: split; the AB test's ``median_planning_wall_s``; a bed's and a pick's ``wall_s`` and ``times_s``).
WALL_CLOCK = {"wall_s", "planning_wall_s", "median_planning_wall_s", "real_time_factor", "timing_s", "times_s"}
#: ... and the measured parts of the harvest's time accounting (sums of ``times_s``: computing,
#: the camera's rendering included); what the arm did (``robot_motion``, ``arm_motion``, its
#: split) is simulated time and is compared.
MEASURED = {"time_per_mushroom_s": {"computation", "total", "split"},
            "cycle_per_mushroom_s": {"scan", "perception", "grasp", "plan"}}


def without_timings(doc: Any) -> Any:
    """``doc`` less the wall-clock fields above (everything else compared as is, floats exactly)."""
    if isinstance(doc, list):
        return [without_timings(v) for v in doc]
    if not isinstance(doc, dict):
        return doc
    out = {}
    for key, value in doc.items():
        if key in WALL_CLOCK:
            continue
        if key in MEASURED and isinstance(value, dict):
            value = {k: v for k, v in value.items() if k not in MEASURED[key]}
        out[key] = without_timings(value)
    return out


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[None]:
    """A private 2-CPU Ray for the module (``run_tasks`` uses an initialised Ray and leaves it
    running). ``address="local"``: a new one even where this machine runs another Ray (a
    ``ray start`` cluster, ``RAY_ADDRESS``), which would otherwise refuse ``num_cpus``."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAY_USAGE_STATS_ENABLED", "0")
        mp.delenv("RAY_ADDRESS", raising=False)
        import ray

        ray.init(address="local", num_cpus=2, include_dashboard=False)
        try:
            yield
        finally:
            ray.shutdown()


def _invoke(*args: str) -> None:
    r = CliRunner().invoke(cli, list(args), catch_exceptions=False)
    assert r.exit_code == 0, r.output


def test_abtest_on_ray_gives_the_local_summary(tmp_path: Path, ray_cluster: None) -> None:
    # --workers 1 locally: what each plan gets on Ray (the summary records the workers)
    small = ["abtest", "--seeds", "2", "--samples", "8", "--horizon", "6"]
    _invoke(*small, "--workers", "1", "--out", str(tmp_path / "local"))
    _invoke(*small, "--ray", "auto", "--out", str(tmp_path / "ray"))
    local, on_ray = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("local", "ray"))
    assert [s["seed"] for s in on_ray["per_seed"]] == [0, 1]           # put back in seed order
    assert [s["A"]["cap_friction"] for s in on_ray["per_seed"]] == [1.0, 1.0]
    assert on_ray["per_seed"][0]["A"]["workers"] == 1
    assert without_timings(on_ray) == without_timings(local)
    for seed in (0, 1):
        for case in ("A", "B"):   # every plan's files, written by the driver
            assert (tmp_path / "ray" / f"seed{seed}_{case}" / "plan.json").exists()
    assert (tmp_path / "ray" / "fig7.png").exists()


@pytest.mark.slow
def test_eval_on_ray_gives_the_local_eval_json(tmp_path: Path, ray_cluster: None) -> None:
    """Each bed on Ray plans with 1 rollout worker and runs Open3D on 1 thread; so does the local run
    here. Open3D's ICP on more threads sums in an order that varies from run to run (TBB's work
    stealing: ``threads.py``), and two runs of the same bed, Ray or not, then differ in the last bits."""
    from mushroom_harvest.threads import open3d_threads

    small = ["eval", "--beds", "2", "--singles", "--samples", "8", "--set", "mppi.horizon=6"]
    with open3d_threads(1):
        _invoke(*small, "--workers", "1", "--out", str(tmp_path / "local"))
    _invoke(*small, "--ray", "auto", "--out", str(tmp_path / "ray"))
    local, on_ray = (json.loads((tmp_path / d / "eval.json").read_text()) for d in ("local", "ray"))
    assert [b["bed"] for b in on_ray["per_bed"]] == [0, 1]             # aggregated in bed order
    assert without_timings(on_ray) == without_timings(local)
    for b in ("bed_000", "bed_001"):   # each task wrote its bed's folder: the same bed, the same run
        run = {d: json.loads((tmp_path / d / b / "summary.json").read_text()) for d in ("local", "ray")}
        assert without_timings(run["ray"]) == without_timings(run["local"])
        assert (tmp_path / "ray" / b / "bed.yaml").read_text() == (tmp_path / "local" / b / "bed.yaml").read_text()
        assert json.loads((tmp_path / "ray" / b / "run.json").read_text())["status"] == "completed"
    assert (tmp_path / "ray" / "eval.png").exists()


@pytest.mark.parametrize("command", ["abtest", "eval"])
def test_a_bad_ray_address_is_one_line_exit_code_2(tmp_path: Path, command: str) -> None:
    r = subprocess.run([sys.executable, "-m", "mushroom_harvest.cli", command, "--ray", "nonsense",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--ray" in r.stderr and "nonsense" in r.stderr
    assert not (tmp_path / "o").exists()   # refused before anything was written


def test_open3d_on_one_thread_registers_the_same_every_time() -> None:
    """What the eval comparison rests on: within ``open3d_threads(1)`` an ICP is the same bits each
    time, and the limit ends with the block."""
    import numpy as np
    import open3d as o3d

    from mushroom_harvest.threads import open3d_threads, open3d_threads_now

    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.1, 0.1, (20000, 2))
    surface = np.c_[xy, 0.01 * np.sin(40 * xy[:, 0]) * np.cos(30 * xy[:, 1])]

    def cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(0.003)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.012, max_nn=30))
        return pc

    source = cloud(surface + rng.normal(0, 1e-4, surface.shape))
    target = cloud(surface + np.array([0.002, -0.001, 0.0005]))
    before = open3d_threads_now()
    with open3d_threads(1) as limited:
        assert limited and open3d_threads_now() == 1
        runs = {np.asarray(o3d.pipelines.registration.registration_icp(
            source, target, 0.016, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            o3d.pipelines.registration.ICPConvergenceCriteria(1e-7, 1e-7, 40)).transformation).tobytes()
            for _ in range(30)}
    assert len(runs) == 1
    assert open3d_threads_now() == before
