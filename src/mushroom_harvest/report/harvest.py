"""The run report of a harvest: one HTML page with, for every pick, the scan and its detections, the
grasps and the chosen target, the plan's plots and the outcome; and the evaluation figure."""

from __future__ import annotations

import html
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

STATUS_COLOUR = {"harvested": "#2e7d32", "not detached": "#c62828", "lost": "#ef6c00", "unreachable": "#6a1b9a",
                 "plan failed": "#6a1b9a", "no mushroom there": "#616161"}


def _img(path: str | None, alt: str) -> str:
    return f'<img src="{html.escape(path)}" alt="{html.escape(alt)}" style="max-width:32%">' if path else ""


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return html.escape(str(v))


def write_report(summary: dict[str, Any], out: Path, video: str | None = None) -> Path:
    """``out/report.html`` from a harvest ``summary`` (``HarvestResult.summary()``)."""
    path = out / "report.html"
    path.write_text(report_html(summary, video))
    return path


def _rerun_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("rerun-sdk")
    except metadata.PackageNotFoundError:
        return "<the version that wrote it>"


def _selective(summary: dict[str, Any]) -> str:
    """The selective-harvest line: ready ones harvested, and what became of the small ones (none on a
    bed of ready mushrooms only, or in a summary written before these counts)."""
    if not summary.get("small_total"):
        return ""
    return (f"<p>Selective harvest: {summary['ready_harvested']} of {summary['ready_total']} ready mushrooms "
            f"harvested; of {summary['small_total']} small ones (pins, buttons) {summary['left_standing']} left "
            f"standing, {summary['small_disturbed']} disturbed, {summary['small_torn_out']} torn out.</p>")


def report_html(summary: dict[str, Any], video: str | None = None) -> str:
    """The report page of a harvest ``summary``."""
    rows = "".join(
        f"<tr><td>{m['id']}</td><td>{'yes' if m['harvested'] else 'no'}</td><td>{m['peak_grip_force_N']:.2f}</td>"
        f"<td>{m.get('over_f_safe_s', 0.0) * 1e3:.0f}</td>"
        f"<td>{'yes' if m['bruised'] else 'no'}</td><td>{m['attempts']}</td>"
        f"<td>{'yes' if m.get('collateral') else 'no'}</td></tr>" for m in summary["mushrooms"])
    t = summary["time_per_mushroom_s"]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>mushroom-harvest run</title>",
        "<style>body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:3px 8px}h2{margin-top:2em}</style></head><body>",
        "<h1>Harvest run</h1>",
        f"<p>{summary['harvested']} of {len(summary['mushrooms'])} mushrooms harvested in {summary['picks']} picks; "
        f"success rate (harvested, not bruised) {summary['success_rate']:.0%}, bruise rate "
        f"{summary['bruise_rate']:.0%}, collateral detachments {summary['collateral_detached']}; "
        f"the loop ended: {html.escape(summary['end_reason'])}. Wall time {summary['wall_s']:.0f} s.</p>",
        _selective(summary),
        f"<p>Per harvested mushroom: computation {t['computation']:.1f} s, robot motion {t['robot_motion']:.1f} s "
        f"(simulated), total {t['total']:.1f} s; split "
        + ", ".join(f"{k} {v:.1f} s" for k, v in t["split"].items()) + ".</p>",
    ]
    cycle = summary.get("cycle_per_mushroom_s")
    if cycle:
        arm = ", ".join(f"{k} {v:.2f} s" for k, v in cycle["arm_motion_split"].items())
        ref = "; ".join(f"{html.escape(k)}: {v} s" for k, v in cycle["reference_whole_cycle_s"].items())
        parts.append(f"<p>The cycle per mushroom: scan {cycle['scan']:.1f} s, perception {cycle['perception']:.1f} s, "
                     f"grasp {cycle['grasp']:.2f} s, plan {cycle['plan']:.1f} s (wall time on this machine), "
                     f"arm motion <b>{cycle['arm_motion']:.2f} s</b> ({arm}). Whole cycles published: {ref}.</p>")
    if video:
        parts.append(f'<video src="{html.escape(video)}" controls style="max-width:100%"></video>')
    if summary.get("recording"):
        rrd = html.escape(summary["recording"])
        parts.append(f"<p>3D recording of the run: <a href='{rrd}'>{rrd}</a> (the fused clouds, detections, "
                     "grasps, the real world's hand, arm and mushrooms, each plan's master with its sampled hand "
                     "paths, and the forces over time, on one timeline in simulated seconds). Open it with the "
                     f"Rerun viewer of the same version: <code>pip install rerun-sdk=={_rerun_version()}</code>, "
                     f"then <code>rerun {rrd}</code>.</p>")
    sensing = summary.get("sensing")
    if sensing:
        parts.append(f"<p>The robot's own verdicts (from its joint, flange and fingertip sensors and the rescan) "
                     f"agreed with the judge on {sensing['agree']} of {sensing['judged']} executed picks.</p>")
    parts.append("<table><tr><th>id</th><th>harvested</th><th>peak grip, any physics step (N)</th>"
                 "<th>time above f_safe (ms)</th><th>bruised</th>"
                 f"<th>attempts</th><th>torn out picking another</th></tr>{rows}</table>")
    for p in summary["pick_log"]:
        colour = STATUS_COLOUR.get(p["status"], "#000")
        parts.append(f"<h2>Pick {p['index'] + 1}: <span style='color:{colour}'>{html.escape(p['status'])}</span></h2>")
        facts = {"detections": p["detections"], "target detection": p["target_detection"],
                 "robot's verdict (sensed)": p.get("verdict") or "-",
                 "true mushroom (judge only)": p["true_id"], "peak grip on it (N)": p["peak_grip_force_N"],
                 "collateral detached": p["collateral_detached"], "neighbours disturbed": p["disturbed"],
                 "robot motion (s)": p["robot_s"], "max arm tracking error (rad)": p["max_tracking_error_rad"]}
        if p.get("plan"):
            pl = p["plan"]
            facts.update({"plan: motion": pl.get("motion"), "plan: detach at (s)": pl.get("detach_time_s"),
                          "plan: tilt at detach (deg)": pl.get("tilt_at_detach_deg"),
                          "plan: peak grip (N)": pl.get("peak_grip_force_N")})
        if p.get("selection"):
            facts["selection"] = p["selection"].get("reason", "")
        if p["reason"]:
            facts["why"] = p["reason"]
        facts.update({f"time: {k} (s)": v for k, v in p["times_s"].items()})
        parts.append("<table>" + "".join(f"<tr><th>{html.escape(k)}</th><td>{_fmt(v)}</td></tr>"
                                         for k, v in facts.items()) + "</table><p>")
        files = p.get("files", {})
        parts.append(_img(files.get("scan"), "scan and detections") + _img(files.get("grasps"), "grasps")
                     + _img(files.get("plan"), "plan") + _img(files.get("outcome"), "outcome") + "</p>")
    parts.append("</body></html>")
    return "\n".join(parts)


def plot_pick(trace: Sequence[tuple[float, float]], marks: Sequence[tuple[str, float]], plan: Any, stretch: float,
              f_safe_N: float, status: str, path: Path) -> Path:
    """The robot's fingertip force sensors (both fingers' sum) over the pick, the segments marked, with the
    plan's commanded grip over the uproot segment and f_safe."""
    import numpy as np

    t = np.array([a for a, _ in trace])
    f = np.array([b for _, b in trace])
    t0 = marks[0][1] if marks else (t[0] if len(t) else 0.0)
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(t - t0, f, color="#1565c0", label="fingertip sensors, both fingers (real world)")
    ax.axhline(f_safe_N, color="#c62828", ls="--", label="f_safe")
    up = dict(marks).get("uproot")
    if up is not None and plan is not None:
        ax.step(np.asarray(plan.grip_t_s) * stretch + up - t0, plan.grip_N, where="post", color="#2e7d32",
                alpha=0.7, label="plan's grip command" + (f" (stretched x{stretch:.2f})" if stretch > 1.001 else ""))
    for name, tm in marks:
        ax.axvline(tm - t0, color="#9e9e9e", lw=0.6)
        ax.text(tm - t0, ax.get_ylim()[1] * 0.97, name, rotation=90, va="top", fontsize=7)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("N")
    ax.set_title(f"outcome: {status}")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_eval(per_bed: Sequence[dict[str, Any]], path: Path) -> Path:
    """Success, bruise and collateral per bed, and the time split per harvested mushroom."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    x = range(len(per_bed))
    axes[0].bar(x, [b["success_rate"] for b in per_bed], color="#2e7d32", label="success (harvested, not bruised)")
    axes[0].plot(x, [b["bruise_rate"] for b in per_bed], "o", color="#c62828", label="bruise rate")
    axes[0].plot(x, [b["collateral_detached"] / max(len(b["mushrooms"]) - 1, 1) for b in per_bed], "s",
                 color="#ef6c00", label="collateral / neighbours")
    axes[0].set_xticks(list(x), [f"{b['bed']}\n(n={len(b['mushrooms'])})" for b in per_bed], fontsize=7)
    axes[0].set_ylim(0, 1.05)
    axes[0].set_title("per bed")
    axes[0].legend(fontsize=7)
    keys = sorted({k for b in per_bed for k in b["time_per_mushroom_s"]["split"]})
    bottom = [0.0] * len(per_bed)
    for k in keys:
        vals = [b["time_per_mushroom_s"]["split"].get(k, 0.0) for b in per_bed]
        axes[1].bar(x, vals, bottom=bottom, label=k)
        bottom = [a + v for a, v in zip(bottom, vals, strict=True)]
    robot = [b["time_per_mushroom_s"]["robot_motion"] for b in per_bed]
    axes[1].bar(x, robot, bottom=bottom, label="robot motion (sim)", color="#90a4ae")
    axes[1].set_ylabel("s per harvested mushroom")
    axes[1].set_title("time split")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, default=float))
