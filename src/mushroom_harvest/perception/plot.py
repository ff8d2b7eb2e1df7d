"""A picture of the detections over the fused point cloud: a top view and a perspective view."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ..scene import Scene
from .estimate import Detection

MAX_POINTS = 40000


def _rim(d: Detection, n: int = 48) -> np.ndarray:
    """The cap's rim circle (world frame), at the top of its margin band."""
    u = d.axis
    e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    centre = d.apex - 0.75 * d.cap_height * u
    phi = np.linspace(0.0, 2.0 * np.pi, n)
    return centre + 0.5 * d.cap_diameter * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)


def plot_detections(points: np.ndarray, detections: Sequence[Detection], path: str | Path,
                    truth: Scene | None = None, seed: int = 0) -> None:
    """Top view (cloud coloured by height, rims, apexes, axes) and a perspective view; ground-truth
    apexes as crosses when ``truth`` has mushrooms."""
    rng = np.random.default_rng(seed)
    pts = points if len(points) <= MAX_POINTS else points[rng.choice(len(points), MAX_POINTS, replace=False)]
    fig = plt.figure(figsize=(13, 6))
    top = fig.add_subplot(1, 2, 1)
    persp = fig.add_subplot(1, 2, 2, projection="3d")
    z_mm = 1e3 * pts[:, 2]
    sc = top.scatter(1e3 * pts[:, 0], 1e3 * pts[:, 1], c=z_mm, s=0.3, cmap="viridis", rasterized=True)
    persp.scatter(1e3 * pts[:, 0], 1e3 * pts[:, 1], z_mm, c=z_mm, s=0.2, cmap="viridis", rasterized=True)
    for i, d in enumerate(detections):
        rim = 1e3 * _rim(d)
        tip = 1e3 * (d.apex + 0.03 * d.axis)
        a = 1e3 * d.apex
        top.plot(rim[:, 0], rim[:, 1], color="crimson", lw=1.2)
        top.plot([a[0], tip[0]], [a[1], tip[1]], color="crimson", lw=1.0)
        top.plot(a[0], a[1], "o", color="crimson", ms=3)
        top.annotate(f"{i}: {d.score:.2f}", (a[0], a[1]), xytext=(6, 6), textcoords="offset points", fontsize=7,
                     bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.75})
        persp.plot(rim[:, 0], rim[:, 1], rim[:, 2], color="crimson", lw=1.2)
        persp.plot([a[0], tip[0]], [a[1], tip[1]], [a[2], tip[2]], color="crimson", lw=1.5)
    if truth is not None and truth.mushrooms:
        gt = 1e3 * np.array([m.apex for m in truth.mushrooms])
        top.plot(gt[:, 0], gt[:, 1], "x", color="white", ms=6, mew=1.5, label="true apex")
        persp.plot(gt[:, 0], gt[:, 1], gt[:, 2], "x", color="black", ms=5)
        top.legend(loc="upper right", fontsize=8, facecolor="0.5")
    top.set_aspect("equal")
    top.set_xlabel("x (mm)")
    top.set_ylabel("y (mm)")
    top.set_title(f"top view: {len(detections)} detections (rim, apex, axis, score)")
    fig.colorbar(sc, ax=top, label="z (mm)", shrink=0.8)
    persp.set_xlabel("x (mm)")
    persp.set_ylabel("y (mm)")
    persp.set_zlabel("z (mm)")
    persp.view_init(elev=35, azim=-60)
    span = np.ptp(1e3 * pts[:, :2], axis=0).max() if len(pts) else 300.0
    persp.set_box_aspect((1.0, 1.0, max(0.15, float(np.ptp(z_mm)) / max(span, 1e-9)) if len(pts) else 0.3))
    persp.set_title("perspective")
    fig.tight_layout()
    fig.savefig(str(path), dpi=130)
    plt.close(fig)
