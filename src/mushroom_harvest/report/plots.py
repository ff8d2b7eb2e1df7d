"""Figures a person would rather look at than read."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

if TYPE_CHECKING:
    from ..sim.demo import DemoResult


def plot_demo(result: DemoResult, path: Path) -> Path:
    """Root stress against S_y, grip force against f_safe, tilt and lift over time."""
    log = result.log
    t = np.asarray(log.t_s)
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    axes[0].plot(t, np.asarray(log.von_mises_Pa) / 1e3, label="Von Mises at the root")
    axes[0].axhline(result.yield_stress_Pa / 1e3, color="r", ls="--", label="S_y")
    axes[0].set_ylabel("stress (kPa)")
    axes[1].plot(t, log.grip_N, label="total grip force")
    axes[1].axhline(result.f_safe_N, color="r", ls="--", label="f_safe")
    axes[1].set_ylabel("force (N)")
    axes[2].plot(t, log.tilt_deg, label="tilt (deg)")
    axes[2].plot(t, log.lift_mm, label="apex lift (mm)")
    axes[2].set_xlabel("time (s)")
    if result.detach_time_s is not None:
        for ax in axes:
            ax.axvline(result.detach_time_s, color="k", ls=":", lw=1)
    phases = np.asarray(log.phase)
    for name in dict.fromkeys(log.phase):
        start = t[np.argmax(phases == name)]
        axes[0].annotate(name, (start, axes[0].get_ylim()[1]), fontsize=7, va="top")
    for ax in axes:
        ax.legend(fontsize=8, loc="upper left")
        ax.grid(alpha=0.3)
    fig.suptitle(f"scripted interaction, mushroom {result.target_id}: "
                 + ("detached" if result.detached else "not detached"))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
