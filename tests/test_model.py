"""The engine-free root model (eq. 1-3) and the parameter bounds the README derives ("Parameters and why")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mushroom_harvest.config import Config, MushroomConfig
from mushroom_harvest.mushroom.geometry import mass_properties, volume_m3
from mushroom_harvest.mushroom.model import (
    RootSection,
    classify_motion,
    pull_failure_force_N,
    root_stiffness,
    root_stress,
    side_failure_force_N,
    stress_of,
)
from mushroom_harvest.scene import MushroomSpec, default_mushroom, generate_bed


def test_section_properties() -> None:
    s = RootSection(0.015)
    assert s.area_m2 == pytest.approx(math.pi * 0.015**2 / 4)
    assert s.second_moment_m4 == pytest.approx(math.pi * 0.015**4 / 64)
    assert s.polar_moment_m4 == pytest.approx(2 * s.second_moment_m4)


def test_stiffness_eq1_with_our_bending_reading() -> None:
    mat = Config().mushroom
    k = root_stiffness(0.015, mat)
    s = RootSection(0.015)
    G = mat.young_modulus_Pa / (2 * (1 + mat.poisson_ratio))
    assert k.pull_N_m == pytest.approx(mat.young_modulus_Pa * s.area_m2 / mat.root_length_m)
    assert k.rot_Nm_rad == pytest.approx(G * s.polar_moment_m4 / mat.root_length_m)
    assert k.bend_Nm_rad == pytest.approx(0.2 * G * s.area_m2 * mat.root_length_m)


def test_von_mises_eq2_and_tension_side() -> None:
    d = 0.015
    s = RootSection(d)
    # pure axial tension, pure bending, pure torsion
    assert stress_of(1.0, 0, 0, d).von_mises_Pa == pytest.approx(1.0 / s.area_m2)
    assert stress_of(0, 1e-3, 0, d).von_mises_Pa == pytest.approx(1e-3 * s.fibre_m / s.second_moment_m4)
    tau = 1e-3 * s.fibre_m / s.polar_moment_m4
    assert stress_of(0, 0, 1e-3, d).von_mises_Pa == pytest.approx(math.sqrt(3) * tau)
    # combined: sigma_x adds on the tensile fibre, then eq. 2
    *_, vm = root_stress(0.5, 5e-4, 5e-4, d)
    sx = 0.5 / s.area_m2 + 5e-4 * s.fibre_m / s.second_moment_m4
    assert vm == pytest.approx(math.sqrt(sx**2 + 3 * (5e-4 * s.fibre_m / s.polar_moment_m4) ** 2))
    # pure compression does not uproot
    assert stress_of(-2.0, 0, 0, d).von_mises_Pa == 0.0


def test_failure_loads_and_why_bending_wins() -> None:
    mat = Config().mushroom
    d, h = 0.015, 0.035
    ratio = pull_failure_force_N(d, mat) / side_failure_force_N(d, h, mat)
    assert ratio == pytest.approx(8 * h / d)  # A h c / I
    # a side force needs 15-20x less force to bend than to pull for a harvest-size mushroom
    assert 12 < ratio < 25


def test_classify_motion_rule() -> None:
    assert classify_motion(8000, 1000, 0) == "pull"
    assert classify_motion(1000, 8000, 100) == "bend"
    assert classify_motion(100, 200, 8000) == "twist"
    assert classify_motion(5000, 4000, 0) == "mixed"


def test_mass_integration_matches_closed_form_volume() -> None:
    dims = (0.015, 0.03, 0.045, 0.02)
    assert mass_properties(*dims, 800.0).mass_kg == pytest.approx(800 * volume_m3(*dims), rel=1e-4)


def _mass_and_com(spec: MushroomSpec, mat: MushroomConfig) -> tuple[float, float]:
    p = spec.mass_properties(mat)
    return p.mass_kg, float(p.com_m[2])


def test_ab_window_on_defaults() -> None:
    """mu_B f_safe < S_y A + m g < mu_A f_safe (README, "Parameters and why") for the default mushroom."""
    cfg = Config()
    spec = default_mushroom()
    m, _ = _mass_and_com(spec, cfg.mushroom)
    need = pull_failure_force_N(spec.stem_diameter, cfg.mushroom) + m * cfg.sim.gravity_m_s2
    f_safe = cfg.gripper.f_safe_N
    assert 0.3 * f_safe < need < 1.0 * f_safe
    # with a margin on both sides, so the AB test is not decided by a few percent
    assert need / (0.3 * f_safe) > 1.4 and (1.0 * f_safe) / need > 1.4


def test_every_generated_mushroom_stands_under_its_weight() -> None:
    """K_bend > m g h: the default E keeps every harvest-size mushroom upright (a mushroom below
    the bound topples)."""
    cfg = Config()
    g = cfg.sim.gravity_m_s2
    worst = np.inf
    for seed in range(5):
        for spec in generate_bed(12, seed).mushrooms:
            m, h = _mass_and_com(spec, cfg.mushroom)
            k = root_stiffness(spec.stem_diameter, cfg.mushroom).bend_Nm_rad
            worst = min(worst, k / (m * g * h))
    assert worst > 1.2  # with a margin: a mushroom near the bound leans far under small loads
    # and the scaled E the paper names, 10 kPa, would not hold the default mushroom up
    soft = cfg.replace(mushroom={"young_modulus_Pa": 1.0e4}).mushroom
    m, h = _mass_and_com(default_mushroom(), soft)
    assert root_stiffness(0.015, soft).bend_Nm_rad < m * g * h
