"""A picture of grasps over the fused point cloud: a top view and a side view."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ..perception.estimate import Detection
from .grasp import Grasp

MAX_POINTS = 40000
MAX_GRASPS = 30


def plot_grasps(points: np.ndarray, detections: Sequence[Detection], grasps: Sequence[Grasp], path: str | Path,
                target: tuple[int, int] | None = None, title: str = "", finger_m: float = 0.02, seed: int = 0) -> None:
    """Top view (x-y, cloud coloured by height) and side view (x-z) with each grasp drawn as its
    two finger pads (the open hand's width across the closing axis), coloured by quality; the
    chosen grasp (``target = (mushroom_index, grasp_index)``) in red with its mushroom circled."""
    rng = np.random.default_rng(seed)
    pts = points if len(points) <= MAX_POINTS else points[rng.choice(len(points), MAX_POINTS, replace=False)]
    fig, (top, side) = plt.subplots(1, 2, figsize=(13, 6), gridspec_kw={"width_ratios": [1.0, 1.3]})
    sc = top.scatter(pts[:, 0], pts[:, 1], c=1e3 * pts[:, 2], s=0.3, cmap="Greys", alpha=0.6)
    side.scatter(pts[:, 0], pts[:, 2], c=1e3 * pts[:, 2], s=0.3, cmap="Greys", alpha=0.4)
    fig.colorbar(sc, ax=top, label="height (mm)", shrink=0.7)
    cmap = plt.get_cmap("viridis")
    shown = list(range(min(len(grasps), MAX_GRASPS)))
    if target is not None and target[1] not in shown:
        shown.append(target[1])
    for j in reversed(shown):
        g = grasps[j]
        chosen = target is not None and j == target[1]
        colour = "red" if chosen else cmap(float(g.quality))
        y, x = g.closing_axis, np.cross(g.closing_axis, g.approach)
        for s in (1.0, -1.0):
            c = g.position + s * y * g.width / 2.0
            a, b = c - x * finger_m / 2.0, c + x * finger_m / 2.0
            top.plot([a[0], b[0]], [a[1], b[1]], color=colour, lw=2.5 if chosen else 1.5)
        p, q = g.position - 0.06 * g.approach, g.position
        top.plot([g.position[0] - y[0] * g.width / 2, g.position[0] + y[0] * g.width / 2],
                 [g.position[1] - y[1] * g.width / 2, g.position[1] + y[1] * g.width / 2], color=colour, lw=0.6)
        side.plot([p[0], q[0]], [p[2], q[2]], color=colour, lw=2.0 if chosen else 1.0)
        side.plot(q[0], q[2], "o", color=colour, ms=4 if chosen else 2)
    if target is not None and 0 <= target[0] < len(detections):
        d = detections[target[0]]
        phi = np.linspace(0.0, 2.0 * np.pi, 60)
        top.plot(d.apex[0] + 0.6 * d.cap_diameter * np.cos(phi), d.apex[1] + 0.6 * d.cap_diameter * np.sin(phi),
                 "r--", lw=1.0)
    for i, d in enumerate(detections):
        top.annotate(str(i), (d.apex[0], d.apex[1]), fontsize=7, color="tab:blue")
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_title("top view: finger pads of the best grasps (colour: quality; red: chosen)")
    side.set_aspect("equal")
    side.set_xlabel("x (m)")
    side.set_ylabel("z (m)")
    side.set_title("side view: approach (6 cm before the TCP)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
