"""``mushroom-harvest sysid``: measured trials in, a configuration fragment (and Fig. 4) out."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click
import yaml

from ..config import Config, ConfigError, load_config
from ..mushroom.model import root_stiffness
from .fit import MODULUS_NAME, SysIdResult, identify
from .reader import MOTIONS, find_trial_files, load_trial


def sample_dir() -> Path:
    """The shipped synthetic sample data set (``data/sysid_sample``)."""
    return Path(__file__).resolve().parent.parent / "data" / "sysid_sample"


def _sig(value: float, digits: int = 4) -> float:
    return float(f"{value:.{digits}g}")


def fragment(result: SysIdResult, scale: float, root_length: str = "config") -> dict[str, Any]:
    """The ``mushroom`` section the simulation loads: the measured E, the scaled E, and the
    dimensionless / unscaled values as identified (sysid/__init__.py, "Scaling")."""
    section: dict[str, Any] = {
        "measured_young_modulus_Pa": _sig(result.young_modulus.value),
        "young_modulus_Pa": _sig(result.young_modulus.value * scale),
        "poisson_ratio": _sig(result.poisson_ratio),
        "bend_anisotropy": _sig(result.bend_anisotropy.value),
        "yield_stress_Pa": _sig(result.yield_stress.value),
    }
    if root_length == "measured":
        section["root_length_m"] = _sig(result.root_length_m)
    return {"mushroom": section}


def _kpa(value: float) -> str:
    return f"{value / 1e3:.4g}"


def _pm(value: float, se: float) -> str:
    """``value ± se`` in kPa, the error to two significant digits."""
    return f"{value / 1e3:.4g} ± {se / 1e3:.2g}"


def summary_lines(result: SysIdResult) -> list[str]:
    """The identified values with how each was obtained (printed, and the YAML's comments)."""
    E, G, Eb, a, S = (result.young_modulus, result.shear_modulus, result.bending_modulus,
                      result.bend_anisotropy, result.yield_stress)
    nu_check = "ok" if result.poisson_raw == result.poisson_ratio else f"OUT OF RANGE, raw {result.poisson_raw:.3f}"
    modes = ", ".join(f"{m} {_kpa(v)}" for m, v in result.yield_by_motion.items())
    return [
        f"E   = {_pm(E.value, E.se)} kPa   median over {E.n} pull trials (sigma = N/A, epsilon = delta/L)",
        f"G   = {_pm(G.value, G.se)} kPa   median over {G.n} twist trials (tau = T r/J, gamma = phi r/L)",
        f"E_b = {_kpa(min(Eb.values))}-{_kpa(max(Eb.values))} kPa over {Eb.n} bend trials (sigma = M c/I, "
        "epsilon = theta c/L; it scales with (L/d)^2 under eq. 1, so trials combine through the anisotropy)",
        f"nu  = {result.poisson_ratio:.4g} ± {result.poisson_se:.2g}   E/(2G) - 1, physical range [0, 0.5]: {nu_check}",
        f"bend_anisotropy = {a.value:.4g} ± {a.se:.2g}   K_bend/(G A L) = E_b I/(G A L^2) per bend trial, median",
        f"S_y = {_pm(S.value, S.se)} kPa   median Von Mises stress at failure over all {S.n} trials "
        f"(per motion: {modes} kPa)",
    ]


def trial_lines(result: SysIdResult) -> list[str]:
    head = (f"{'trial':<28} {'motion':<6} {'d mm':>5} {'L mm':>5} {'modulus kPa':>17} {'R2':>6} "
            f"{'region':>8} {'fail kPa':>8} {'VM kPa':>7}")
    rows = [head]
    for f in result.fits:
        name = Path(f.trial.source).name[:28]
        mod = f"{MODULUS_NAME[f.motion]} {f.modulus_Pa / 1e3:7.1f} ± {f.line.slope_se / 1e3:4.1f}"
        region = f"{f.line.level_lo:.0%}-{f.line.level_hi:.0%}"
        rows.append(f"{name:<28} {f.motion:<6} {f.trial.stem_diameter_m * 1e3:5.1f} {f.trial.root_length_m * 1e3:5.1f} "
                    f"{mod:>17} {f.line.r2:6.3f} {region:>8} {f.failure_stress_Pa / 1e3:8.3f} "
                    f"{f.von_mises_at_failure_Pa / 1e3:7.3f}")
    return rows


def standing_check(cfg: Config) -> str:
    """The stability bound K_bend > m g h (README, "Parameters and why") for the default mushroom under ``cfg``."""
    from ..scene import default_mushroom

    spec = default_mushroom()
    mass = spec.mass_properties(cfg.mushroom)
    need = mass.mass_kg * cfg.sim.gravity_m_s2 * float(mass.com_m[2])
    k = root_stiffness(spec.stem_diameter, cfg.mushroom).bend_Nm_rad
    verdict = "stands" if k > need else "TOPPLES: raise the scale or keep the config's root_length_m"
    return (f"standing check, default mushroom: K_bend = {k:.4g} N m/rad vs m g h = {need:.4g} N m "
            f"({k / need:.2f}x): {verdict}")


def params_text(result: SysIdResult, scale: float, scale_note: str, root_length: str, base: Config,
                sources: Sequence[str]) -> tuple[str, Config]:
    """The YAML text of params.yaml (fragment + comments) and the configuration it yields over
    ``base`` (validated: an unloadable fragment is an error, never a written file)."""
    frag = fragment(result, scale, root_length)
    try:
        cfg = base.replace(mushroom=frag["mushroom"])
    except ConfigError as exc:
        raise ConfigError(f"sysid: the fitted values do not make a valid configuration ({exc})") from None
    counts = ", ".join(f"{len(result.by_motion(m))} {m}" for m in MOTIONS)
    synthetic = sum(f.trial.is_synthetic for f in result.fits)
    m = frag["mushroom"]
    lines = [f"# Mushroom parameters identified by `mushroom-harvest sysid` from {len(result.fits)} trials ({counts})"]
    if synthetic:
        lines.append(f"# NOTE: {synthetic} of these trials are labelled synthetic in their header (not measurements)")
    lines += [f"#   {s}" for s in sources]
    lines.append("# Measured values (unscaled):")
    lines += [f"#   {s}" for s in summary_lines(result)]
    lines += [
        "# Kinodynamic scaling (paper section III-A): young_modulus_Pa = measured_young_modulus_Pa * scale",
        f"#   = {m['measured_young_modulus_Pa']:.4g} Pa * {scale:.4g} = {m['young_modulus_Pa']:.4g} Pa; "
        f"scale: {scale_note}",
        "#   poisson_ratio and bend_anisotropy are ratios and carry over unchanged; yield_stress_Pa is NOT scaled",
        "#   (README, \"Parameters and why\": the grip-friction window pins S_y in absolute terms; E only sets",
        "#   how far the root deflects before it fails).",
    ]
    if root_length == "measured":
        lines.append(f"# root_length_m = the specimens' median root length {result.root_length_m:.4g} m (--root-length "
                     "measured)")
    else:
        lines.append(f"# root_length_m not written: the simulation keeps its rod length "
                     f"({base.mushroom.root_length_m:g} m, the root zone); the specimens' median root length was "
                     f"{result.root_length_m:.4g} m")
    lines.append(f"# {standing_check(cfg)}")
    lines += [f"# WARNING: {w}" for w in result.warnings]
    body = yaml.safe_dump(frag, sort_keys=False, default_flow_style=False)
    return "\n".join(lines) + "\n" + body, cfg


def run_sysid(data: Sequence[str], out: str, plot: str | None, scale: float | None, config_path: str | None,
              root_length: str, echo: Any = click.echo) -> SysIdResult:
    """The whole command: read, fit, write params.yaml (and the figure); returns the result."""
    base = load_config(config_path)
    paths = list(data) if data else [str(sample_dir())]
    if not data:
        echo(f"no DATA given: using the shipped synthetic sample {paths[0]}")
    files = find_trial_files(paths)
    trials = [load_trial(f) for f in files]
    result = identify(trials)
    if scale is None:
        scale = base.mushroom.young_modulus_Pa / base.mushroom.measured_young_modulus_Pa
        scale_note = (f"{scale:.4g} = config young_modulus_Pa {base.mushroom.young_modulus_Pa:.4g} / "
                      f"measured_young_modulus_Pa {base.mushroom.measured_young_modulus_Pa:.4g} (the default)")
    else:
        scale_note = f"{scale:.4g} (--scale)"
    if not (math.isfinite(scale) and scale > 0):
        raise ConfigError(f"sysid: --scale = {scale!r}: must be a positive number")
    text, cfg = params_text(result, scale, scale_note, root_length, base, [str(f) for f in files])
    for line in trial_lines(result):
        echo(line)
    for line in summary_lines(result):
        echo(line)
    echo(f"scale {scale_note}: simulation young_modulus_Pa = {cfg.mushroom.young_modulus_Pa:.4g} Pa")
    echo(standing_check(cfg))
    for w in result.warnings:
        echo(f"warning: {w}")
    try:
        Path(out).write_text(text)
    except OSError as exc:
        raise ConfigError(f"{out}: cannot write ({exc.strerror})") from None
    echo(f"wrote {out}")
    if plot:
        from .plot import plot_sysid

        try:
            plot_sysid(result, plot)
        except OSError as exc:
            raise ConfigError(f"{plot}: cannot write ({exc.strerror})") from None
        echo(f"wrote {plot}")
    return result


@click.command("sysid")
@click.argument("data", nargs=-1, type=click.Path())
@click.option("--out", type=click.Path(dir_okay=False), default="params.yaml", show_default=True,
              help="configuration fragment to write (YAML; `load_config` accepts it as it is)")
@click.option("--plot", type=click.Path(dir_okay=False), default=None, help="also write the Fig. 4-like figure (.png)")
@click.option("--scale", type=float, default=None,
              help="kinodynamic scale on E for the simulation [default: the config's young_modulus_Pa / "
                   "measured_young_modulus_Pa]")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="base configuration whose E ratio gives the default scale (and that the fragment is checked over)")
@click.option("--root-length", type=click.Choice(["config", "measured"]), default="config", show_default=True,
              help="config: keep the simulation's rod length; measured: write the specimens' median root length")
def sysid_cmd(data: tuple[str, ...], out: str, plot: str | None, scale: float | None, config_path: str | None,
              root_length: str) -> None:
    """Identify E, nu, the bending anisotropy and S_y from stress-strain trials (paper Fig. 4).

    DATA: trial CSV files or folders of them (format: `python -c "import mushroom_harvest.sysid as s;
    help(s)"`); none given: the shipped synthetic sample."""
    run_sysid(data, out, plot, scale, config_path, root_length)
