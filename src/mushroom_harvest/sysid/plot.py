"""The Fig. 4-like figure: stress-strain per motion, the fitted lines, the failure points."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .fit import MODULUS_NAME, STRAIN_NAME, STRESS_NAME, SysIdResult
from .reader import MOTIONS


def plot_sysid(result: SysIdResult, path: str | Path) -> Path:
    """One panel per motion: each trial's curve to just past its failure, the least-squares line
    over its near-linear region (bold), its failure point, and the pooled S_y in that panel's
    stress measure (tau = S_y / sqrt(3) for the twist)."""
    path = Path(path)
    estimates = {"pull": result.young_modulus, "bend": result.bending_modulus, "twist": result.shear_modulus}
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    for ax, motion in zip(axes, MOTIONS, strict=True):
        fits = result.by_motion(motion)
        colours = plt.cm.viridis(np.linspace(0.0, 0.85, max(len(fits), 1)))
        for fit, colour in zip(fits, colours, strict=False):
            stop = min(len(fit.strain), fit.failure_index + 1 + max(3, fit.failure_index // 50))
            ax.plot(fit.strain[:stop] * 100, fit.stress_Pa[:stop] / 1e3, color=colour, lw=0.6, alpha=0.6,
                    label=Path(fit.trial.source).name)
            line = fit.line
            xs = fit.strain[line.start:line.stop]
            xl = np.array([float(np.min(xs)), float(np.max(xs))])
            ax.plot(xl * 100, (line.intercept + line.slope * line.attenuation * xl) / 1e3, color="k", lw=1.6)
            ax.plot(fit.failure_strain * 100, fit.failure_stress_Pa / 1e3, "o", mfc="none", mec="r", ms=7)
        s_mode = result.yield_stress.value / (math.sqrt(3.0) if motion == "twist" else 1.0)
        ax.axhline(s_mode / 1e3, color="r", ls="--", lw=1,
                   label="S_y / sqrt(3)" if motion == "twist" else "S_y")
        est = estimates[motion]
        if motion == "bend":  # E_b depends on each specimen's L/d under eq. 1: show the range
            title = (f"bend: E_b = {min(est.values) / 1e3:.0f}-{max(est.values) / 1e3:.0f} kPa, anisotropy "
                     f"{result.bend_anisotropy.value:.3f} (n = {est.n})")
        else:
            title = f"{motion}: {MODULUS_NAME[motion]} = {est.value / 1e3:.1f} ± {est.se / 1e3:.2g} kPa (n = {est.n})"
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(f"strain (%), {STRAIN_NAME[motion]}")
        ax.set_ylabel(f"stress (kPa), {STRESS_NAME[motion]}")
        ax.set_ylim(bottom=min(0.0, ax.get_ylim()[0]))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    nu, a = result.poisson_ratio, result.bend_anisotropy
    fig.suptitle(f"System identification: nu = {nu:.3f} ± {result.poisson_se:.3f}, bending anisotropy = "
                 f"{a.value:.3f} ± {a.se:.3f}, S_y = {result.yield_stress.value / 1e3:.2f} ± "
                 f"{result.yield_stress.se / 1e3:.2f} kPa (black: least-squares line over the near-linear "
                 "region; o: failure)",
                 fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
