"""The judge's contact trace of one pick's target (``harvest.trace_contacts``): what a lost cap did.

Every physics step of the pick's execution, the true state of the mushroom aimed at: its cap's
position and tilt, whether its root still holds, and each contact on it, from the fingers (where on
the cap: the height above the cap's underside, so the rim band is ``0 .. margin_height`` and more
is the dome; the contact normal's component along the cap's axis, 0 on the band, up to ~0.5 on
the dome; the normal force), from the casing (on the cap, on the stem) and from other mushrooms.

It reads the simulator, not the robot's sensors: ground truth, written beside the pick's other
files (``pick_NN/contacts.npz`` and ``contacts.png``) for a person to look at, never read by the
loop. Reading contacts does not change the physics: a run with the trace is the run without it.
The use it was made for: ``mushroom-harvest redo-pick RUN --pick N --out DIR --set
harvest.trace_contacts=true`` on a lost pick shows whether the fingers slid up onto the dome,
when the root failed, and whether the casing pushed the rim (docs/beds.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..mushroom.geometry import margin_height
from ..sim.gripper import FINGERS
from ..sim.mushroom import CAP_LINK, STEM_LINK

if TYPE_CHECKING:
    from .world import RealWorld

#: the trace's columns, one row per physics step (SI units; heights on the cap above its underside)
COLUMNS: tuple[str, ...] = (
    "t_s", "attached", "cap_x_m", "cap_y_m", "cap_z_m", "tilt_deg",
    "left_force_N", "left_low_m", "left_high_m", "left_normal_along_axis",
    "right_force_N", "right_low_m", "right_high_m", "right_normal_along_axis",
    "casing_on_cap_N", "casing_on_stem_N", "others_N",
)
_COL = {name: i for i, name in enumerate(COLUMNS)}


@dataclass
class ContactTrace:
    """The per-step record of mushroom ``mushroom_id``'s contacts (``COLUMNS``); a finger that
    touches nothing has force 0 and NaN heights and normal."""

    mushroom_id: int
    stem_height_m: float
    cap_height_m: float
    rows: list[np.ndarray] = field(default_factory=list)

    def record(self, world: RealWorld) -> None:
        """One row from ``world``'s state after a physics step."""
        m = world.sim.mushroom(self.mushroom_id)
        p, uid = world.world.p, m.body.uid
        origin, axis, _ = m.axis_state()    # the stem's frame: the root point, the axis up
        row = np.full(len(COLUMNS), np.nan)
        row[_COL["t_s"]] = world.sim.time_s
        row[_COL["attached"]] = float(m.attached)
        row[_COL["cap_x_m"]:_COL["cap_z_m"] + 1] = origin
        row[_COL["tilt_deg"]] = float(np.degrees(np.arccos(np.clip(axis[2], -1.0, 1.0))))
        hand = world.gripper.body.uid
        for name, finger in zip(("left", "right"), FINGERS, strict=True):
            cps = p.getContactPoints(bodyA=hand, bodyB=uid, linkIndexA=finger)
            row[_COL[f"{name}_force_N"]] = sum(c[9] for c in cps)
            if cps:
                height = np.array([(np.asarray(c[6]) - origin) @ axis for c in cps]) - self.stem_height_m
                # PyBullet's normal on B (the cap) points out of it, towards the finger: its part
                # along the axis is 0 on the band and positive where the finger presses the dome
                along = np.array([np.asarray(c[7]) @ axis for c in cps])
                row[_COL[f"{name}_low_m"]], row[_COL[f"{name}_high_m"]] = height.min(), height.max()
                row[_COL[f"{name}_normal_along_axis"]] = float(np.average(along, weights=[max(c[9], 1e-9)
                                                                                           for c in cps]))
        casing, cap, stem, others = world.sim.casing.uid, 0.0, 0.0, 0.0
        for c in p.getContactPoints(bodyA=uid):
            if c[2] == casing:
                cap += c[9] if c[3] == CAP_LINK else 0.0
                stem += c[9] if c[3] == STEM_LINK else 0.0
            elif c[2] != hand and c[2] != uid:
                others += c[9]
        row[_COL["casing_on_cap_N"]], row[_COL["casing_on_stem_N"]], row[_COL["others_N"]] = cap, stem, others
        self.rows.append(row)

    def array(self) -> np.ndarray:
        return np.asarray(self.rows, dtype=float).reshape(-1, len(COLUMNS))

    def save(self, path: Path, marks: list[tuple[str, float]] | None = None) -> Path:
        """``path`` (.npz): ``columns`` and ``rows``, the cap's stem and cap height, and the pick's
        segments (``mark_names``, ``mark_t_s``: each segment's start, the trace's clock)."""
        marks = marks or []
        np.savez_compressed(path, columns=np.array(COLUMNS), rows=self.array(), mushroom_id=self.mushroom_id,
                            stem_height_m=self.stem_height_m, cap_height_m=self.cap_height_m,
                            mark_names=np.array([n for n, _ in marks], dtype=str),
                            mark_t_s=np.array([t for _, t in marks], dtype=float))
        return path

    def plot(self, path: Path, marks: list[tuple[str, float]] | None = None, status: str = "") -> Path:
        """Three panels over the pick: each finger's normal force on the cap and the casing's; where
        on the cap each finger touches (its rim band shaded); the cap's tilt and rise."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        a = self.array()
        t0 = marks[0][1] if marks else (a[0, 0] if len(a) else 0.0)
        t = a[:, 0] - t0
        fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        colours = {"left": "#1565c0", "right": "#ef6c00"}
        for name, colour in colours.items():
            ax[0].plot(t, a[:, _COL[f"{name}_force_N"]], color=colour, lw=1, label=f"{name} finger on the cap")
            ax[1].fill_between(t, a[:, _COL[f"{name}_low_m"]] * 1e3, a[:, _COL[f"{name}_high_m"]] * 1e3,
                               color=colour, alpha=0.5, lw=0, label=f"{name} finger's contacts")
        ax[0].plot(t, a[:, _COL["casing_on_cap_N"]], color="#5d4037", lw=1, label="casing on the cap")
        ax[0].plot(t, a[:, _COL["casing_on_stem_N"]], color="#8d6e63", lw=1, ls=":", label="casing on the stem")
        ax[0].set_ylabel("normal force (N)")
        ax[1].axhspan(0.0, margin_height(self.cap_height_m) * 1e3, color="#9e9e9e", alpha=0.25,
                      label="the cap's rim band (above: the dome)")
        ax[1].set_ylabel("height on the cap (mm)")
        ax[2].plot(t, a[:, _COL["tilt_deg"]], color="#2e7d32", label="tilt (deg)")
        if len(a):
            ax[2].plot(t, (a[:, _COL["cap_z_m"]] - a[0, _COL["cap_z_m"]]) * 1e3, color="#6a1b9a",
                       label="rise of the root point (mm)")
        ax[2].set_xlabel("time (s)")
        freed = np.flatnonzero(a[:, _COL["attached"]] < 0.5) if len(a) else []
        for axis in ax:
            for _, tm in marks or []:
                axis.axvline(tm - t0, color="#bdbdbd", lw=0.6)
            if len(freed):
                axis.axvline(t[freed[0]], color="#c62828", ls="--", lw=0.8)
            axis.legend(fontsize=7, loc="upper right")
        for name, tm in marks or []:
            ax[0].text(tm - t0, ax[0].get_ylim()[1] * 0.97, name, rotation=90, va="top", fontsize=7)
        ax[0].set_title(f"the target's contacts (ground truth){': ' + status if status else ''}; "
                        "dashed red: its root failed")
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return path


def load_trace(path: Path) -> dict[str, Any]:
    """A saved trace as ``{column: array}`` plus its ``mushroom_id``, ``stem_height_m``,
    ``cap_height_m`` and ``marks`` (``{segment: start, s}``)."""
    with np.load(path) as z:
        out: dict[str, Any] = {str(c): z["rows"][:, i] for i, c in enumerate(z["columns"])}
        for key in ("mushroom_id", "stem_height_m", "cap_height_m"):
            out[key] = z[key].item()
        out["marks"] = {str(n): float(t) for n, t in zip(z["mark_names"], z["mark_t_s"], strict=True)}
    return out
