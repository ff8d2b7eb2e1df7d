"""Issue 18: every run folder records how it was made (run.json); every command takes --set."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mushroom_harvest.config import ConfigError, load_config, parse_setting, settings
from mushroom_harvest.scene import generate_bed


def test_set_overrides_the_file_and_is_validated_like_it(tmp_path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("mppi: {samples: 40}\nperception: {scan: {views: 5}}\n")
    with settings(["mppi.samples=30", "perception.scan.views=4", "harvest.uproot_control=closed-loop"]):
        c = load_config(cfg)
    assert (c.mppi.samples, c.perception.scan.views, c.harvest.uproot_control) == (30, 4, "closed-loop")
    assert load_config(cfg).mppi.samples == 40          # only inside the run
    assert parse_setting("cost.w_goal=1e4") == ("cost", {"w_goal": 1e4})
    finer = ["sim.control_dt_s=0.004", "mppi.rollout_physics_dt_s=0.001", "mujoco.rollout_physics_dt_s=0.001"]
    with settings(finer):          # a rule across keys sees all the overrides together
        assert load_config(None).sim.control_dt_s == 0.004
    for bad, message in (("mppi.samples", "section.key=value"), ("mppi.samplez=3", "unknown key"),
                         ("mppi.samples=-1", "out of range"), ("nope.x=1", "unknown section")):
        with pytest.raises(ConfigError, match=message), settings([bad]):
            pass


def test_a_scan_run_folder_records_its_command_configuration_and_versions(tmp_path) -> None:
    bed = tmp_path / "bed.yaml"
    generate_bed(2, 3).save(bed)
    cli = [sys.executable, "-m", "mushroom_harvest.cli", "scan", "--scene", str(bed)]
    r = subprocess.run([*cli, "--out", str(tmp_path / "o"), "--set", "perception.scan.views=3", "--seed", "4"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    made = json.loads((tmp_path / "o" / "run.json").read_text())
    assert made["status"] == "completed" and made["options"]["seed"] == 4
    assert made["config"]["perception"]["scan"]["views"] == 3 and made["config"]["mppi"]["samples"] == 60
    assert "--set" in made["command"] and made["options"]["set"] == ["perception.scan.views=3"]
    assert made["versions"]["mujoco"] and made["versions"]["python"] and made["wall_s"] > 0
    assert made["git"] is None or len(made["git"]["commit"]) == 40
    r = subprocess.run([*cli, "--out", str(tmp_path / "bad"), "--set", "perception.scan.viewz=3"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "viewz" in r.stderr
    assert not (tmp_path / "bad").exists()              # a run refused at its input leaves nothing
