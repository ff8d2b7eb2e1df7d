"""Issue 7: one whole pick through Algorithm 1, end to end, and the harvest commands' errors."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mushroom_harvest.config import Config
from mushroom_harvest.scene import Scene, generate_bed

CFG = Config()


def _small_bed() -> Scene:
    return generate_bed(1, 11, cluster_probability=0.0)


@pytest.mark.slow
def test_one_whole_pick_end_to_end(tmp_path) -> None:
    """Scan -> detect -> grasp -> select -> Real2Sim -> MPPI -> IK/RRT -> execute -> drop -> rescan,
    on a one-mushroom bed with true parameters perturbed; judged by the real world's ground truth."""
    from mushroom_harvest.pipeline import harvest

    cfg = CFG.replace(mppi={"samples": 16, "horizon": 10})
    result = harvest(_small_bed(), cfg, seed=0, out=tmp_path, workers=1)
    s = result.summary()
    assert len(s["mushrooms"]) == 1
    m = s["mushrooms"][0]
    assert m["harvested"], s["pick_log"]
    assert not m["bruised"] and m["peak_grip_force_N"] > 0.5   # it was gripped, below f_safe
    assert s["end_reason"] == "no mushroom left to pick"        # the rescan found the bed empty
    first = s["pick_log"][0]
    assert first["plan"]["detached"] and first["robot_s"] > 1.0
    assert first["plan"]["reached_goal"]   # the master carried the freed cap to its goal
    assert (tmp_path / "pick_01" / "plan.png").exists() and (tmp_path / "pick_01" / "scan.png").exists()
    json.dumps(s, default=float)


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mushroom_harvest.cli", *args], capture_output=True, text=True,
                          timeout=120)


def test_cli_rejects_bad_input_in_one_line(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("bed: {size: [0.3]}\nmushrooms: []\n")
    r = _run("harvest", "--scene", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "bed.size" in r.stderr
    r = _run("eval", "--min-mushrooms", "8", "--max-mushrooms", "5", "--out", str(tmp_path))
    assert r.returncode == 2 and "min-mushrooms" in r.stderr


@pytest.mark.slow
def test_a_root_that_cannot_fail_is_tried_max_attempts_times_then_skipped(tmp_path) -> None:
    """The documented retry rule: a place is attempted harvest.max_attempts times, then skipped."""
    from dataclasses import replace

    from mushroom_harvest.pipeline import harvest

    scene = _small_bed()
    strong = replace(scene.mushrooms[0], material={"yield_stress_Pa": 1e8})
    cfg = CFG.replace(mppi={"samples": 8, "horizon": 6, "time_limit_s": 0.2},
                      mushroom={"yield_stress_Pa": 1e8}, harvest={"max_attempts": 2})
    result = harvest(replace(scene, mushrooms=(strong,)), cfg, seed=1, workers=1)
    s = result.summary()
    assert [p["status"] for p in s["pick_log"]] == ["plan failed", "plan failed"]
    assert s["end_reason"] == "only skipped mushrooms left"
    assert s["mushrooms"][0]["attempts"] == 2 and not s["mushrooms"][0]["harvested"]
