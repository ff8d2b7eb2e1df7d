"""How high up its rim the hand must hold each ready cap of the held-out rough beds, per finger shape.

    .venv/bin/python benchmarks/grip_raise.py [--sets 2 3 4] [--runs DIR ...] \
        [--out benchmarks/results/grip_raise.json]

On a rough casing the open fingers' tips keep ``harvest.finger_casing_clearance_m`` above the
casing under them (``motion.pick.casing_grip_height``), so where the casing stands high beside a
sunk cap the hand holds it higher up its rim than the middle of the band: its "raise". Flat plates
raised far up a sunk cap bear on the top of the band and the dome, and the cap is lost far more
often (docs/beds.md). For every ready cap of the beds ``benchmarks/harvest.py --rough 8 --seed S``
generates (seeds ``(S + 2) * 1000 + b``, the true beds), this computes the lowest raise over
twelve yaws 15 deg apart from 0 (``motion.pick.grasp_yaw`` tries the same steps about the
detector's yaw; a yaw and its twin share the fingers' footprint), for each finger shape:

- ``franka_2mm``, ``franka_1mm``: the configured fingers (the Franka hand's: 20 mm wide, 8 mm
  thick), their tips 2 mm and 1 mm above the casing (``harvest.finger_casing_clearance_m``);
- ``thin_2mm``, ``thin_1mm``: ``configs/thin_fingertips.yaml``'s fingertips (12 mm wide, 4 mm
  thick), 2 mm and 1 mm above it.

``--runs``: harvest run folders (``runs/benchmark_harvest/<name>/seed<S>/rough``, the ``bed_NNN``
folders below them); in each, the first pick at each ready cap is counted by the raise the loop
held it at (from its perceived casing): harvested on that pick, harvested later, or not. For each
raised first pick it also gives what the true bed asks of the true cap at the loop's yaw (with the
run's own fingers) and the lowest the true bed allows over the twelve yaws: the first against the
held raise is how far perception moved the grip, the second against the first what the loop's
choice of yaw cost (neighbours, undetected pins and lost caps rule yaws out; the lowest raise here
looks at the casing alone). Geometry only: no physics runs here (a few seconds).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from mushroom_harvest.config import Config, load_config
from mushroom_harvest.evaluate import bed_plan, bed_scene
from mushroom_harvest.motion.pick import YAW_STEP_RAD, casing_grip_height
from mushroom_harvest.scene import MushroomSpec, Scene, load_scene, sink_depth_m
from mushroom_harvest.task import grasp_opening_m, grip_height

THIN = Path(__file__).resolve().parents[1] / "configs" / "thin_fingertips.yaml"
BANDS_MM = (0.5, 5.0, 6.5)   # raise bands: none, up to 5 mm, 5-6.5 mm, more
BAND_NAMES = ("none", f"{BANDS_MM[0]:g}-{BANDS_MM[1]:g} mm", f"{BANDS_MM[1]:g}-{BANDS_MM[2]:g} mm",
              f"> {BANDS_MM[2]:g} mm", "refused")


def band(raise_mm: float | None) -> str:
    """The raise's band name (BAND_NAMES); "refused" where no yaw fits."""
    if raise_mm is None:
        return BAND_NAMES[-1]
    return BAND_NAMES[int(np.searchsorted(BANDS_MM, raise_mm))]


def raise_mm(scene: Scene, spec: MushroomSpec, yaw_rad: float, cfg: Config) -> float | None:
    """The raise ``scene``'s casing asks of ``spec`` at ``yaw_rad`` (mm); None where refused."""
    h, _ = casing_grip_height(spec, scene.bed, yaw_rad, grasp_opening_m(spec), cfg)
    return None if h is None else round((h - grip_height(replace(spec, grip_height_m=None))) * 1e3, 2)


def lowest_raise_mm(scene: Scene, spec: MushroomSpec, cfg: Config) -> float | None:
    """The lowest raise (mm) over the loop's twelve yaws; None where every yaw is refused."""
    raises = [r for k in range(12) if (r := raise_mm(scene, spec, k * YAW_STEP_RAD, cfg)) is not None]
    return min(raises) if raises else None


def rough_beds(set_seed: int, beds: int = 8, pins: int = 8) -> list[tuple[int, Scene]]:
    """(bed seed, bed) of what ``benchmarks/harvest.py --rough beds --seed set_seed`` harvests
    (its ``evaluate_beds`` call: seed ``set_seed + 2``, 4-8 ready caps, ``pins`` pins)."""
    options = {"casing": "rough", "pins": pins}
    return [(bed_seed, bed_scene(n, bed_seed, bed_options=options))
            for n, bed_seed in bed_plan(beds, set_seed + 2, min_mushrooms=4, max_mushrooms=8)]


def join_run(root: Path, min_d: float) -> dict[str, object]:
    """First picks at each ready cap of one run's bed folders, by the raise the loop held it at;
    and, for each raised one, what the true bed asked at the loop's yaw and at the best of the
    twelve (with the run's own fingers): the first against the held raise is the perceived
    casing's error under the fingers, the second against the first what the yaw cost."""
    out = {b: {"first_picks": 0, "harvested_first": 0, "harvested_later": 0} for b in BAND_NAMES[:-1]}
    picks = []
    true_minus_held, yaw_cost, refused_by_truth = [], [], 0
    for bed in sorted(Path(root).glob("bed_*")):
        summary = json.loads((bed / "summary.json").read_text())
        scene = load_scene(bed / "bed.yaml")
        cfg = Config.from_dict(json.loads((bed / "resume.json").read_text())["config"], where=str(bed))
        specs = {m.id: m for m in scene.mushrooms}
        ready = {m.id for m in scene.mushrooms if m.cap_diameter >= min_d}
        seen: dict[int, dict] = {}
        for p in summary["pick_log"]:
            tid = p.get("true_id")
            if tid in ready and tid not in seen and p.get("hold"):
                seen[tid] = p
        later = {p.get("true_id") for p in summary["pick_log"] if p["status"] == "harvested"}
        for tid, p in seen.items():
            raised = float(p["hold"]["raised_mm"])
            first = p["status"] == "harvested"
            counts = out[band(raised)]
            counts["first_picks"] += 1
            counts["harvested_first"] += first
            counts["harvested_later"] += (not first) and tid in later
            row = {"bed": bed.name, "true_id": tid, "raised_mm": raised, "status": p["status"]}
            if raised > BANDS_MM[0]:
                at_yaw = raise_mm(scene, specs[tid], np.radians(p["hold"]["yaw_deg"]), cfg)
                lowest = lowest_raise_mm(scene, specs[tid], cfg)
                row.update(true_raise_at_yaw_mm=at_yaw, true_lowest_raise_mm=lowest)
                if at_yaw is None:
                    refused_by_truth += 1
                else:
                    true_minus_held.append(at_yaw - raised)
                    if lowest is not None:
                        yaw_cost.append(at_yaw - lowest)
            picks.append(row)

    def median(v: list[float]) -> float | None:
        return round(float(np.median(v)), 2) if v else None

    raised_summary = {"picks": len(true_minus_held) + refused_by_truth,
                      "refused_by_the_truth_at_that_yaw": refused_by_truth,
                      "true_minus_held_mm": {"median": median(true_minus_held),
                                             "max": round(max(true_minus_held), 2) if true_minus_held else None},
                      "yaw_cost_mm": {"median": median(yaw_cost), "over_1mm": sum(c > 1.0 for c in yaw_cost)}}
    return {"by_raise": out, "raised_first_picks": raised_summary, "picks": picks}


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--sets", type=int, nargs="+", default=[2, 3, 4], help="harvest.py --seed values")
    ap.add_argument("--runs", type=Path, nargs="*", default=[], help="harvest run folders to join outcomes from")
    ap.add_argument("--out", default="benchmarks/results/grip_raise.json")
    args = ap.parse_args()
    base = Config()
    thin = load_config(THIN)
    variants = {f"{name}_{mm}mm": cfg.replace(harvest={"finger_casing_clearance_m": mm * 1e-3})
                for name, cfg in (("franka", base), ("thin", thin)) for mm in (2, 1)}
    min_d = base.harvest.min_cap_diameter_m
    caps = []
    for s in args.sets:
        for bed_seed, scene in rough_beds(s):
            for m in scene.mushrooms:
                if m.cap_diameter < min_d:
                    continue
                row = {"set": s, "bed_seed": bed_seed, "id": m.id, "cap_diameter_mm": round(m.cap_diameter * 1e3, 1),
                       "sink_mm": round(sink_depth_m(scene.bed, m) * 1e3, 2)}
                for v, cfg in variants.items():
                    row[f"raise_mm_{v}"] = lowest_raise_mm(scene, m, cfg)
                caps.append(row)
    summary = {}
    for v in variants:
        counts = {b: 0 for b in BAND_NAMES}
        for c in caps:
            counts[band(c[f"raise_mm_{v}"])] += 1
        raises = [c[f"raise_mm_{v}"] for c in caps]
        raised = [r for r in raises if r is not None and r > BANDS_MM[0]]
        summary[v] = {"ready_caps": len(caps), "by_raise": counts,
                      "median_raise_of_raised_mm": round(float(np.median(raised)), 2) if raised else None}
    fingers = {v: {"finger_width_m": c.gripper.finger_width_m, "finger_thickness_m": c.gripper.finger_thickness_m,
                   "finger_casing_clearance_m": c.harvest.finger_casing_clearance_m} for v, c in variants.items()}
    result = {"benchmark": "grip_raise", "sets": args.sets, "variants": fingers, "bands_mm": BANDS_MM,
              "summary": summary, "caps": caps}
    if args.runs:
        # named by their last three folders (<run>/seed<S>/rough), not by where they lie here
        result["runs"] = {"/".join(Path(r).parts[-3:]): join_run(r, min_d) for r in args.runs}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    runs = {r: {"by_raise": v["by_raise"], "raised_first_picks": v["raised_first_picks"]}
            for r, v in result.get("runs", {}).items()}
    print(json.dumps({"summary": summary, **({"runs": runs} if runs else {})}, indent=2))


if __name__ == "__main__":
    main()
