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


def plot_top_side(points: np.ndarray, detections: Sequence[Detection], path: str | Path,
                  truth: Scene | None = None, region: tuple[np.ndarray, float] | None = None,
                  seed: int = 0) -> None:
    """``detect``'s picture, in the bed frame (casing z = 0, z up): a top view (x, y) and a side
    view (x, z) of the cloud coloured by height, every detection numbered (its index in
    detections.json) with its cap circle (the rim) and its axis; true apexes as crosses; the VGN
    cube's outline (``region``: origin and edge) in the top view."""
    rng = np.random.default_rng(seed)
    pts = points if len(points) <= MAX_POINTS else points[rng.choice(len(points), MAX_POINTS, replace=False)]
    span_x = float(np.ptp(pts[:, 0])) if len(pts) else 0.3
    span_y = float(np.ptp(pts[:, 1])) if len(pts) else 0.3
    width = 14.0
    fig, (top, side) = plt.subplots(2, 1, figsize=(width, width * (span_y / max(span_x, 1e-9)) * 0.55 + 3.5),
                                    gridspec_kw={"height_ratios": [max(span_y, 1e-3) / max(span_x, 1e-3) * 2.2, 1.0]})
    z_mm = 1e3 * pts[:, 2]
    sc = top.scatter(1e3 * pts[:, 0], 1e3 * pts[:, 1], c=z_mm, s=0.3, cmap="viridis", rasterized=True)
    side.scatter(1e3 * pts[:, 0], z_mm, c=z_mm, s=0.2, cmap="viridis", rasterized=True)
    fs = 8 if len(detections) < 30 else 6
    for i, d in enumerate(detections):
        rim = 1e3 * _rim(d)
        a = 1e3 * d.apex
        tip = 1e3 * (d.apex + 0.015 * d.axis)
        foot = 1e3 * (d.apex - 0.75 * d.cap_height * d.axis)   # the rim circle's centre
        for ax, (u, v) in ((top, (0, 1)), (side, (0, 2))):
            ax.plot(rim[:, u], rim[:, v], color="crimson", lw=1.0)
            ax.plot([foot[u], tip[u]], [foot[v], tip[v]], color="crimson", lw=0.9)
            ax.plot(a[u], a[v], "o", color="crimson", ms=2.5)
            ax.annotate(str(i), (a[u], a[v]), xytext=(4, 4), textcoords="offset points", fontsize=fs,
                        bbox={"boxstyle": "round,pad=0.12", "fc": "white", "ec": "none", "alpha": 0.8})
    if truth is not None and truth.mushrooms:
        gt = 1e3 * np.array([m.apex for m in truth.mushrooms])
        top.plot(gt[:, 0], gt[:, 1], "x", color="white", ms=5, mew=1.2, label="true apex")
        side.plot(gt[:, 0], gt[:, 2], "x", color="black", ms=4, mew=1.0)
        top.legend(loc="upper right", fontsize=8, facecolor="0.5")
    if region is not None:
        o, size = 1e3 * np.asarray(region[0]), 1e3 * region[1]
        top.plot([o[0], o[0] + size, o[0] + size, o[0], o[0]], [o[1], o[1], o[1] + size, o[1] + size, o[1]],
                 "--", color="orange", lw=1.2, label="VGN cube (tsdf.npy)")
        top.legend(loc="upper right", fontsize=8, facecolor="0.5")
    top.set_aspect("equal")
    side.set_aspect("equal")
    top.set_xlabel("x (mm, bed frame)")
    top.set_ylabel("y (mm)")
    side.set_xlabel("x (mm)")
    side.set_ylabel("z (mm, above the casing plane)")
    top.set_title(f"top view: {len(detections)} detections (number, cap circle, axis)")
    side.set_title("side view (looking along +y)")
    fig.colorbar(sc, ax=top, label="z (mm)", shrink=0.8)
    fig.tight_layout()
    fig.savefig(str(path), dpi=120)
    plt.close(fig)
