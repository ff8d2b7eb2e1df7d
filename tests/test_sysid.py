"""System identification (issue 4): fits against known truth, reader errors through the CLI,
the written params.yaml in the simulation."""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from mushroom_harvest import cli
from mushroom_harvest.config import Config, load_config
from mushroom_harvest.mushroom.model import RootSection, root_stiffness
from mushroom_harvest.scene import default_mushroom
from mushroom_harvest.sim.experiments import measure_stiffness
from mushroom_harvest.sysid import fit_trial, identify, load_trial
from mushroom_harvest.sysid.commands import sample_dir
from mushroom_harvest.sysid.fit import stress_strain
from mushroom_harvest.sysid.reader import Trial, write_trial
from mushroom_harvest.sysid.synthetic import Material, Sensors, synthetic_campaign, synthetic_trial

EXE = Path(sys.executable).parent / "mushroom-harvest"

# ----------------------------------------------------------------------------- helpers


def run_main(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Run the real entry point ``mushroom_harvest.cli.main`` (its error handling included)."""
    argv = sys.argv
    sys.argv = ["mushroom-harvest", *args]
    try:
        cli.main()
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    finally:
        sys.argv = argv
    out = capsys.readouterr()
    return code, out.out, out.err


def write_campaign(trials: list[Trial], folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, tr in enumerate(trials):
        write_trial(tr, folder / f"{tr.motion}_{i:02d}.csv")
    return folder


def truth_of(path: Path) -> dict[str, float]:
    """The generator's truth a synthetic file carries in its header."""
    tr = load_trial(path)
    return {k[len("true_"):]: float(v) for k, v in tr.header.items() if k.startswith("true_")}


# ----------------------------------------------------------------------------- formulas


def test_stress_and_strain_follow_the_section_formulas() -> None:
    d, L, h = 0.015, 0.010, 0.035
    A, I2, J, c = math.pi * d**2 / 4, math.pi * d**4 / 64, math.pi * d**4 / 32, d / 2
    t = np.linspace(0.0, 1.0, 30)
    load, motion = np.linspace(0.0, 0.08, 30), np.linspace(0.0, 0.03, 30)
    mk = lambda m, h_=None: Trial("x", m, d, L, t, load, motion, lever_height_m=h_)  # noqa: E731
    s, e = stress_strain(mk("pull"))
    assert np.allclose(s, load / A) and np.allclose(e, motion / L)
    s, e = stress_strain(mk("bend", h))
    assert np.allclose(s, load * h * c / I2) and np.allclose(e, motion * c / L)
    s, e = stress_strain(mk("twist"))
    assert np.allclose(s, load * c / J) and np.allclose(e, motion * c / L)


def test_generator_is_seeded_and_round_trips_through_csv(tmp_path: Path) -> None:
    a, b = synthetic_trial("bend", 5), synthetic_trial("bend", 5)
    assert np.array_equal(a.load, b.load) and np.array_equal(a.displacement, b.displacement)
    assert not np.array_equal(a.load, synthetic_trial("bend", 6).load)
    write_trial(a, tmp_path / "t.csv")
    back = load_trial(tmp_path / "t.csv")
    assert back.motion == "bend" and back.is_synthetic
    assert back.lever_height_m == pytest.approx(a.lever_height_m, rel=1e-4)
    assert np.allclose(back.load, a.load, rtol=1e-5, atol=1e-12)
    assert np.allclose(back.displacement, a.displacement, rtol=1e-5, atol=1e-12)


# ----------------------------------------------------------------------------- recovering the truth

MATERIALS = {
    "defaults": Material(5.0e5, 0.30, 0.20, 8.0e3),
    "other": Material(3.5e5, 0.40, 0.30, 1.2e4),
}


@pytest.mark.parametrize("name", sorted(MATERIALS))
@pytest.mark.parametrize("noise", [0.005, 0.01, 0.02])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_recovers_known_parameters(name: str, noise: float, seed: int) -> None:
    """Five trials per motion, drift 0.5 % of the peak: E and S_y within 5 %, nu and the
    anisotropy within 10 % (the issue's targets)."""
    truth = MATERIALS[name]
    trials = synthetic_campaign(seed, 5, truth, Sensors(noise=noise, drift=0.005))
    r = identify(trials)
    assert r.young_modulus.value == pytest.approx(truth.young_modulus_Pa, rel=0.05)
    assert r.yield_stress.value == pytest.approx(truth.yield_stress_Pa, rel=0.05)
    assert r.poisson_ratio == pytest.approx(truth.poisson_ratio, rel=0.10)
    assert r.bend_anisotropy.value == pytest.approx(truth.bend_anisotropy, rel=0.10)
    assert r.shear_modulus.value == pytest.approx(truth.shear_modulus_Pa, rel=0.05)
    assert not r.warnings


def test_failure_point_is_not_the_biased_raw_maximum() -> None:
    """At 2 % noise the raw peak overshoots S_y by ~2 noise sd; the rule's failure stress must not."""
    truth = Material()
    errs, raw = [], []
    for seed in range(6):
        f = fit_trial(synthetic_trial("pull", seed, truth, Sensors(noise=0.02, drift=0.0)))
        errs.append(f.von_mises_at_failure_Pa / truth.yield_stress_Pa - 1)
        raw.append(float(np.max(f.stress_Pa)) / truth.yield_stress_Pa - 1)
    assert max(abs(e) for e in errs) < 0.02
    assert np.mean(raw) > 0.03  # why the raw maximum is not used


def test_near_linear_region_excludes_toe_and_softening() -> None:
    """At low noise the region must stop short of failure and its slope be the modulus within 1 %."""
    truth = Material()
    for seed in range(3):
        tr = synthetic_trial("twist", seed, truth, Sensors(noise=0.001, drift=0.0, offset=0.0))
        f = fit_trial(tr)
        assert f.line.level_hi < 1.0 and f.line.linear_test in ("F-test", "tangent")
        assert f.modulus_Pa == pytest.approx(truth.shear_modulus_Pa, rel=0.01)
        # a line over the whole loading curve, toe and softening included, is further off
        whole = np.polyfit(f.strain[:f.failure_index], f.stress_Pa[:f.failure_index], 1)[0]
        assert abs(whole / truth.shear_modulus_Pa - 1) > 2 * abs(f.modulus_Pa / truth.shear_modulus_Pa - 1)


# ----------------------------------------------------------------------------- malformed input

def _valid_file(tmp_path: Path, motion: str = "bend") -> Path:
    path = tmp_path / f"{motion}.csv"
    write_trial(synthetic_trial(motion, 3), path)
    return path


def _edit(path: Path, fn: Callable[[list[str]], int]) -> tuple[Path, int]:
    """Apply ``fn(lines) -> line index changed`` and return the file and that 1-based line."""
    lines = path.read_text().splitlines()
    i = fn(lines)
    path.write_text("\n".join(lines) + "\n")
    return path, (i + 1 if i is not None else None)


def _data_start(lines: list[str]) -> int:
    return next(i for i, s in enumerate(lines) if s.startswith("time_s")) + 1


def _missing_column(lines: list[str]) -> int:
    i = _data_start(lines) - 1
    for j in range(i, len(lines)):  # drop torque_Nm (the 3rd field) from every line
        cells = lines[j].split(",")
        lines[j] = ",".join(cells[:2] + cells[3:])
    return i


def _missing_field(lines: list[str]) -> None:
    lines[:] = [s for s in lines if not s.startswith("# root_length_m")]


def _time_back(lines: list[str]) -> int:
    i = _data_start(lines) + 40
    cells = lines[i].split(",")
    prev = float(lines[i - 1].split(",")[0])
    lines[i] = ",".join([f"{prev - 0.001:.6f}", *cells[1:]])
    return i


def _nan(lines: list[str]) -> int:
    i = _data_start(lines) + 100
    cells = lines[i].split(",")
    cells[1] = "nan"
    lines[i] = ",".join(cells)
    return i


def _empty_used(lines: list[str]) -> int:
    i = _data_start(lines) + 7
    cells = lines[i].split(",")
    cells[4] = ""
    lines[i] = ",".join(cells)
    return i


def _negative(lines: list[str]) -> int:
    i = next(k for k, s in enumerate(lines) if s.startswith("# stem_diameter_m"))
    lines[i] = "# stem_diameter_m: -0.015"
    return i


def _unknown_motion(lines: list[str]) -> int:
    i = next(k for k, s in enumerate(lines) if s.startswith("# motion"))
    lines[i] = "# motion: push"
    return i


def _short_row(lines: list[str]) -> int:
    i = _data_start(lines) + 3
    lines[i] = lines[i].rsplit(",", 1)[0]
    return i


def _no_failure(lines: list[str]) -> None:
    start = _data_start(lines)
    loads = [float(s.split(",")[1]) for s in lines[start:]]
    peak = int(np.argmax(loads))
    del lines[start + peak - 5:]  # the trial stops before the root fails


MALFORMED = {
    "missing column": (_missing_column, "column 'torque_Nm' missing"),
    "missing header field": (_missing_field, "header field 'root_length_m' missing"),
    "non-monotonic time": (_time_back, "time must increase"),
    "NaN": (_nan, "force_N is NaN"),
    "empty used value": (_empty_used, "rotation_rad is empty"),
    "negative geometry": (_negative, "stem_diameter_m = -0.015: must be a positive length"),
    "unknown motion": (_unknown_motion, "motion = 'push': unknown"),
    "wrong field count": (_short_row, "4 fields, the column line has 5"),
    "no failure": (_no_failure, "no failure"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_input_gives_one_clear_line(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fn, expected = MALFORMED[case]
    path, line = _edit(_valid_file(tmp_path), fn)
    code, out, err = run_main(["sysid", str(path), "--out", str(tmp_path / "p.yaml")], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"error: {path}") and expected in lines[0], lines[0]
    if line is not None:
        assert f"line {line}:" in lines[0]
    assert "Traceback" not in err + out
    assert not (tmp_path / "p.yaml").exists()


def test_malformed_input_through_the_installed_command(tmp_path: Path) -> None:
    path, line = _edit(_valid_file(tmp_path, "pull"), _nan)
    proc = subprocess.run([str(EXE), "sysid", str(path), "--out", str(tmp_path / "p.yaml")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"error: {path}: line {line}: force_N is NaN"
    assert "Traceback" not in proc.stderr


def test_a_missing_motion_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    trials = [t for t in synthetic_campaign(0, 1) if t.motion != "twist"]
    folder = write_campaign(trials, tmp_path / "data")
    code, _, err = run_main(["sysid", str(folder), "--out", str(tmp_path / "p.yaml")], capsys)
    assert code == 2 and "no twist trial" in err and len(err.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- params.yaml

def test_out_of_range_poisson_ratio_is_clamped_with_a_warning(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    truth = Material(poisson_ratio=0.7)  # G too low for a physical nu
    folder = write_campaign(synthetic_campaign(1, 2, truth, Sensors(noise=0.005)), tmp_path / "data")
    out = tmp_path / "p.yaml"
    code, stdout, _ = run_main(["sysid", str(folder), "--out", str(out)], capsys)
    assert code == 0
    assert "warning: Poisson ratio" in stdout and "outside the physical range" in stdout
    text = out.read_text()
    assert "# WARNING: Poisson ratio" in text
    assert load_config(out).mushroom.poisson_ratio == 0.5


def test_params_load_and_the_simulated_stiffness_matches_the_model(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    truth = Material()
    trials = synthetic_campaign(4, 3, truth, Sensors(noise=0.01))
    folder = write_campaign(trials, tmp_path / "data")
    out = tmp_path / "params.yaml"
    code, stdout, _ = run_main(["sysid", str(folder), "--out", str(out)], capsys)
    assert code == 0, stdout
    cfg = load_config(out)
    r = identify([load_trial(p) for p in sorted(folder.glob("*.csv"))])
    defaults = Config().mushroom
    scale = defaults.young_modulus_Pa / defaults.measured_young_modulus_Pa
    m = cfg.mushroom
    assert m.measured_young_modulus_Pa == pytest.approx(r.young_modulus.value, rel=1e-3)
    assert m.young_modulus_Pa == pytest.approx(r.young_modulus.value * scale, rel=1e-3)
    assert m.yield_stress_Pa == pytest.approx(r.yield_stress.value, rel=1e-3)  # not scaled
    assert m.root_length_m == defaults.root_length_m  # the sim keeps its rod (--root-length config)
    assert f"{scale:.4g}" in out.read_text()

    # the model under the fitted material reproduces the specimens' measured bending stiffness
    G_model = m.measured_young_modulus_Pa / (2 * (1 + m.poisson_ratio))
    for f in r.by_motion("bend"):
        sec = RootSection(f.trial.stem_diameter_m)
        k_model = r.bend_anisotropy.value * G_model * sec.area_m2 * f.trial.root_length_m
        assert k_model == pytest.approx(f.stiffness, rel=0.03)

    spec = default_mushroom()
    sim = measure_stiffness(spec, cfg)
    model = root_stiffness(spec.stem_diameter, cfg.mushroom)
    assert sim["pull_N_m"] == pytest.approx(model.pull_N_m, rel=0.05)
    assert sim["bend_Nm_rad"] == pytest.approx(model.bend_Nm_rad, rel=0.05)
    assert sim["rot_Nm_rad"] == pytest.approx(model.rot_Nm_rad, rel=0.05)


def test_scale_and_root_length_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "p.yaml"
    code, _, err = run_main(["sysid", str(sample_dir()), "--out", str(out), "--scale", "0.2",
                             "--root-length", "measured"], capsys)
    assert code == 0, err
    m = load_config(out).mushroom
    assert m.young_modulus_Pa == pytest.approx(0.2 * m.measured_young_modulus_Pa, rel=1e-3)
    lengths = [load_trial(p).root_length_m for p in sorted(sample_dir().glob("*.csv"))]
    assert m.root_length_m == pytest.approx(float(np.median(lengths)), rel=1e-3)
    code, _, err = run_main(["sysid", str(sample_dir()), "--out", str(out), "--scale", "-1"], capsys)
    assert code == 2 and "--scale" in err and len(err.strip().splitlines()) == 1


def test_sysid_on_the_shipped_sample_end_to_end(tmp_path: Path) -> None:
    files = sorted(sample_dir().glob("*.csv"))
    assert {load_trial(p).motion for p in files} == {"pull", "bend", "twist"}
    assert all(load_trial(p).is_synthetic for p in files)
    out, fig = tmp_path / "params.yaml", tmp_path / "fig4.png"
    proc = subprocess.run([str(EXE), "sysid", str(sample_dir()), "--out", str(out), "--plot", str(fig)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert fig.stat().st_size > 20_000 and fig.read_bytes()[:4] == b"\x89PNG"
    cfg = load_config(out)
    assert "synthetic" in out.read_text()
    # every trial's fit against the truth its own header carries (specimens differ by 5 %)
    r = identify([load_trial(p) for p in files])
    for f, p in zip(r.fits, files, strict=True):
        t = truth_of(p)
        truth = Material(t["young_modulus_Pa"], t["poisson_ratio"], t["bend_anisotropy"], t["yield_stress_Pa"])
        expect = {"pull": truth.young_modulus_Pa, "twist": truth.shear_modulus_Pa,
                  "bend": truth.bending_modulus_Pa(f.trial.stem_diameter_m, f.trial.root_length_m)}[f.motion]
        assert f.modulus_Pa == pytest.approx(expect, rel=0.05), p.name
        assert f.von_mises_at_failure_Pa == pytest.approx(truth.yield_stress_Pa, rel=0.05), p.name
    assert cfg.mushroom.yield_stress_Pa == pytest.approx(8.0e3, rel=0.05)
    assert cfg.mushroom.measured_young_modulus_Pa == pytest.approx(5.0e5, rel=0.05)
