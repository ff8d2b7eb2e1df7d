"""Configuration: the paper's values as defaults, YAML round trip, one-line rejections."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mushroom_harvest.config import Config, ConfigError, load_config, save_config


def test_defaults_are_the_papers_tables() -> None:
    cfg = Config()
    # Table II (its force weight 0.005 read per millinewton, see CostConfig.w_force)
    assert (cfg.cost.w_dist, cfg.cost.w_goal, cfg.cost.w_stress) == (8.0, 12.0, 1e-4)
    assert cfg.cost.w_force == 0.005 * 1000
    # Table III
    assert (cfg.mppi.samples, cfg.mppi.horizon, cfg.mppi.sampling) == (60, 20, "halton-spline")
    assert (cfg.mppi.sigma_twist, cfg.mppi.sigma_grip, cfg.mppi.discount) == (0.1, 0.05, 0.95)
    # Table IV
    assert (cfg.sim.control_dt_s, cfg.sim.physics_dt_s, cfg.sim.solver_iterations, cfg.sim.friction_erp) == \
        (0.01, 0.001, 10, 0.02)
    # the paper's safe grip force and the realistic cap friction of case B
    assert cfg.gripper.f_safe_N == 3.0
    assert cfg.mushroom.cap_lateral_friction == 0.3


def test_yaml_round_trip(tmp_path: Path) -> None:
    cfg = Config().replace(mushroom={"yield_stress_Pa": 9000.0}, mppi={"samples": 30})
    path = tmp_path / "c.yaml"
    save_config(cfg, path)
    assert load_config(path) == cfg


@pytest.mark.parametrize(("data", "must_name"), [
    ({"mushroom": {"young_modulus_Pa": -1.0}}, ["mushroom.young_modulus_Pa", "-1.0", "0.0 < x"]),
    ({"mushroom": {"young_modulus_Pa": 0}}, ["mushroom.young_modulus_Pa", "0", "0.0 < x"]),
    ({"mushroom": {"yield_stress_Pa": math.nan}}, ["mushroom.yield_stress_Pa", "nan", "finite"]),
    ({"sim": {"physics_dt_s": "fast"}}, ["sim.physics_dt_s", "'fast'", "number"]),
    ({"mppi": {"samples": 2.5}}, ["mppi.samples", "2.5", "whole number"]),
    ({"mppi": {"sampling": "sobol"}}, ["mppi.sampling", "sobol", "halton-spline"]),
    ({"mushroom": {"poisson_ratio": 0.7}}, ["mushroom.poisson_ratio", "0.7", "0.5"]),
    ({"mushroom": {"colour": 1}}, ["mushroom.colour", "unknown key"]),
    ({"robot": {}}, ["robot", "unknown section"]),
    ({"sim": {"gravity_m_s2": True}}, ["sim.gravity_m_s2", "True", "number"]),
    ({"mppi": {"rollout_physics_dt_s": 0.003}}, ["mppi.rollout_physics_dt_s", "0.003", "divide"]),
    ({"mppi": {"rollout_physics_dt_s": 0.0005}}, ["mppi.rollout_physics_dt_s", "at least sim.physics_dt_s"]),
    ({"cost": {"force_measure": "peak"}}, ["cost.force_measure", "peak", "contact_and_command"]),
    ({"harvest": {"trace_contacts": "yes"}}, ["harvest.trace_contacts", "'yes'", "true or false"]),
    ({"harvest": {"trace_contacts": 1}}, ["harvest.trace_contacts", "1", "true or false"]),
])
def test_bad_values_are_rejected_with_one_line(data: dict, must_name: list[str]) -> None:
    with pytest.raises(ConfigError) as info:
        Config.from_dict(data)
    message = str(info.value)
    assert "\n" not in message
    for part in must_name:
        assert part in message, (part, message)


def test_cli_reports_a_malformed_config_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"mushroom": {"yield_stress_Pa": -5}}))
    broken = tmp_path / "broken.yaml"
    broken.write_text("mushroom: {yield_stress_Pa: [1,\n")
    for path, needle in ((bad, "yield_stress_Pa"), (broken, "not valid YAML")):
        out = subprocess.run([sys.executable, "-m", "mushroom_harvest.cli", "config", "check", str(path)],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 2
        lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in out.stderr, out.stderr


def test_exponent_floats_without_a_sign_are_numbers(tmp_path: Path) -> None:
    """YAML 1.1 would read 5e4 as a string; users write it that way."""
    path = tmp_path / "c.yaml"
    path.write_text("mushroom: {young_modulus_Pa: 5e4, yield_stress_Pa: 8.0e3}\n")
    cfg = load_config(path)
    assert cfg.mushroom.young_modulus_Pa == 5e4 and cfg.mushroom.yield_stress_Pa == 8e3


def test_perception_is_a_section_of_the_one_configuration() -> None:
    """``config show`` lists perception's keys, a YAML reaches them, and a replace merges one
    level down without resetting the section's other keys."""
    from mushroom_harvest.config import describe

    text = describe()
    assert "perception:" in text and "\n  scan:\n" in text and "    views: 6" in text
    assert "  trace_contacts: false " in text and text.count("[true or false]") >= 1
    cfg = Config.from_dict({"perception": {"scan": {"views": 4}, "noise": {"model": "none"}}})
    assert cfg.perception.scan.views == 4 and cfg.perception.noise.model == "none"
    moved = cfg.replace(perception={"scan": {"radius_m": 0.5}})
    assert moved.perception.scan.views == 4 and moved.perception.scan.radius_m == 0.5
    assert Config.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match=r"perception: scan\.views"):
        Config.from_dict({"perception": {"scan": {"views": 0}}})
    with pytest.raises(ConfigError, match=r"camera\.far_m"):
        Config.from_dict({"perception": {"camera": {"far_m": 0.01}}})
