"""Figures a person would rather look at than read."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

if TYPE_CHECKING:
    from ..sim.demo import DemoResult

#: A ``planning.planner.PlanResult`` (not imported: the planner's commands import this module).
PlanResult = Any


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


def plot_plan(result: PlanResult, path: Path) -> Path:
    """plan.png: the cost terms, Von Mises stress against S_y, grip force against f_safe, tilt
    and lift over the master's time."""
    from ..task import COST_TERMS, Q

    q = result.log.array()
    t = np.asarray(result.log.t_s)
    fig, axes = plt.subplots(4, 1, figsize=(7.5, 9), sharex=True)
    terms = result.terms
    for term in COST_TERMS:   # every declared term that is not zero throughout
        if np.any(terms.values[term.name]):
            axes[0].plot(t, terms.values[term.name], label=term.label)
    axes[0].plot(t, terms.total, "k", lw=1.2, label="C_pick (eq. 4)")
    axes[0].set_ylabel("cost per step")
    axes[1].plot(t, q[:, Q["von_mises_Pa"]] / 1e3, label="Von Mises")
    axes[1].plot(t, q[:, Q["axial_Pa"]] / 1e3, lw=0.8, label="axial N/A")
    axes[1].plot(t, q[:, Q["bending_Pa"]] / 1e3, lw=0.8, label="bending M c/I")
    axes[1].axhline(result.yield_stress_Pa / 1e3, color="r", ls="--", label="S_y")
    axes[1].set_ylabel("root stress (kPa)")
    axes[2].plot(t, q[:, Q["grip_N"]], label="measured total grip")
    axes[2].plot(t, q[:, Q["grip_cmd_N"]], lw=0.8, ls=":", label="commanded squeeze")
    axes[2].axhline(result.f_safe_N, color="r", ls="--", label="f_safe")
    axes[2].set_ylabel("force (N)")
    axes[3].plot(t, q[:, Q["tilt_deg"]], label="tilt (deg)")
    axes[3].plot(t, (q[:, Q["apex_z"]] - result.bed_apex_z) * 1e3, label="apex lift above the bed pose (mm)")
    axes[3].set_xlabel("master time (s)")
    if result.detach_time_s is not None:
        for ax in axes:
            ax.axvline(result.detach_time_s, color="k", ls=":", lw=1)
    for ax in axes:
        ax.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
    motion = result.motion or "no detachment"
    fig.suptitle(f"MPPI uprooting plan: cap friction {result.friction}, seed {result.seed}, {motion}")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_abtest(case_a: PlanResult, case_b: PlanResult, path: Path) -> Path:
    """A Fig. 7-like figure: key frames of case A (top) and case B (bottom): the start, half way
    to detachment, detachment, and the end of the plan."""
    rows = [("A: cap friction 1.0", case_a), ("B: cap friction 0.3", case_b)]
    ncol = 4
    fig, axes = plt.subplots(2, ncol, figsize=(3.2 * ncol, 5.4))
    for r, (title, res) in enumerate(rows):
        frames, times = res.log.frames, np.asarray(res.log.frame_t_s)
        if not frames:
            for ax in axes[r]:
                ax.axis("off")
            continue
        t_det = res.detach_time_s if res.detach_time_s is not None else times[-1] / 2
        wanted = [0.0, t_det / 2, t_det, times[-1]]
        for c, t in enumerate(wanted):
            k = int(np.argmin(np.abs(times - t)))
            axes[r, c].imshow(frames[k])
            axes[r, c].set_title(f"t = {times[k]:.2f} s" + (" (detach)" if c == 2 and res.detached else ""),
                                 fontsize=9)
            axes[r, c].axis("off")
        stress = res.stress_at_detach or {}
        label = (f"{title}\n{res.motion or 'not detached'}\ntilt {(res.tilt_at_detach_deg or 0):.1f} deg\n"
                 f"grip {res.peak_grip_force_N:.2f} N\naxial {stress.get('axial_Pa', 0) / 1e3:.1f} kPa\n"
                 f"bend {stress.get('bending_Pa', 0) / 1e3:.1f} kPa")
        axes[r, 0].text(-0.05, 0.5, label, transform=axes[r, 0].transAxes, ha="right", va="center", fontsize=9)
    fig.suptitle("MPPI uprooting, AB test (paper Fig. 7): the same planner, start and costs; only the friction differs")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_plan(result: PlanResult, out: Path, video: bool) -> None:
    """A plan's files: ``plan.json`` (``PlanResult.to_json``), ``plan.png`` and, with ``video``
    and frames, ``plan.mp4``."""
    import json

    from .video import write_video

    out.mkdir(parents=True, exist_ok=True)
    (out / "plan.json").write_text(json.dumps(result.to_json(), indent=2))
    plot_plan(result, out / "plan.png")
    if video and result.log.frames:
        dt = np.diff(result.log.frame_t_s).mean() if len(result.log.frame_t_s) > 1 else 0.04
        write_video(out / "plan.mp4", result.log.frames, fps=1.0 / float(dt))
