"""Perception on rough beds with pins, against the acceptance of issue 19 part 3 (JSON out).

    nice -n 15 .venv/bin/python benchmarks/perception_rough.py [--beds 8] [--first-seed 7000]
        [--flat-beds 8] [--parts rough,geometry,flat] [--out benchmarks/results/perception_rough.json]

Parts:

- ``rough``: ``--beds`` held-out beds ``generate_bed(n, seed, casing="rough", pins=K)`` (8 harvest-size
  caps and 10 pins and small buttons by default; seeds from 7000, never used while building: the
  first held-out set, 5000-5007, was looked at after its run, which added the coverage test of
  ``estimate._coverage``, so it is held out no more; the estimator was built on seeds 101-123),
  scanned by the simulated RGB-D camera (noise, kinematic pose errors, ICP, TSDF with colour) and
  estimated from the perceived local casing surface with the colour cue. A cap is *ready* in
  truth when its diameter is at least ``harvest.min_cap_diameter_m`` (32 mm), as a detection is
  marked. Detections are matched to the true mushrooms one to one by apex within 15 mm
  (``perception.metrics.evaluate``). Reported: ready-cap recall (true ready caps matched by a
  detection marked ready, over true ready caps) and precision (detections marked ready that match
  a true ready cap, over detections marked ready); apex, axis and cap diameter errors of the
  matched ready caps (all, and the partly sunk ones apart: ``scene.sink_depth_m`` > 0); false
  detections (matching no mushroom), those on a clump (apex within ``clump_size_m`` in plan of a
  clump's centre) counted apart; pins and buttons detected and marked ready; the perceived bed's
  casing against the true surface (``Bed.height_at`` on a 5 mm grid over the bed: median, 95th
  percentile and largest error, and the same off the mushrooms' footprints).
- ``geometry``: the same beds with the colour images dropped before fusion (geometry alone: what a
  depth-only camera gives).
- ``flat``: ``--flat-beds`` flat beds exactly as ``benchmarks/perception.py`` draws them (seeds from
  1000), with today's figures from ``benchmarks/results/perception.json`` for the same seeds beside
  them: flat figures must not get worse.

Acceptance: ready-cap recall and precision >= 0.97, apex error median <= 2 mm, axis error median
<= 3 deg, no clump reported as a mushroom, no pin or button marked ready; flat figures no worse.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from perception import _stats  # today's benchmark's statistics (benchmarks/perception.py, beside this)

from mushroom_harvest.casing import _terms
from mushroom_harvest.config import HarvestConfig
from mushroom_harvest.perception import PerceptionConfig
from mushroom_harvest.perception.camera import Camera, DepthFrame
from mushroom_harvest.perception.metrics import evaluate
from mushroom_harvest.perception.perceive import PerceptionResult, perceive
from mushroom_harvest.scene import Bed, Scene, generate_bed, sink_depth_m

ACCEPT = {"ready_recall": 0.97, "ready_precision": 0.97, "apex_median_mm": 2.0, "axis_median_deg": 3.0}
TODAY = Path(__file__).parent / "results" / "perception.json"




class DepthOnly(Camera):
    """A camera's frames without their colour images: a depth-only camera."""

    def __init__(self, camera: Camera) -> None:
        self.camera, self.intrinsics = camera, camera.intrinsics

    def capture(self, pose: np.ndarray) -> DepthFrame:
        return replace(self.camera.capture(pose), color=None)


def scan(scene: Scene, cfg: PerceptionConfig, seed: int, colour: bool) -> PerceptionResult:
    """``perception.perceive.scan_scene``, optionally without the colour images."""
    from mushroom_harvest.perception.camera import SimulatedDepthCamera
    from mushroom_harvest.sim.world import BedSim

    with BedSim(scene) as sim:
        camera: Camera = SimulatedDepthCamera(sim, cfg, seed=np.random.SeedSequence([seed, 0]))
        if not colour:
            camera = DepthOnly(camera)
        return perceive(camera, scene.bed, cfg, seed=seed)


def casing_error(result: PerceptionResult, scene: Scene) -> dict[str, object]:
    """The perceived bed's casing against the true surface on a 5 mm grid over the bed (mm)."""
    bed = result.perceived_bed(Bed(size=scene.bed.size, casing_height=scene.bed.casing_height))
    hx, hy = (s / 2.0 - 0.005 for s in scene.bed.size)
    x, y = np.meshgrid(np.arange(-hx, hx + 1e-9, 0.005), np.arange(-hy, hy + 1e-9, 0.005))
    err = 1e3 * np.abs(bed.height_at(x, y) - scene.bed.height_at(x, y))
    under = np.zeros(x.shape, dtype=bool)
    for m in scene.mushrooms:
        c = m.cap_base_centre
        under |= np.hypot(x - c[0], y - c[1]) < m.cap_diameter / 2.0 + 0.003
    return {"kind": bed.casing.kind, "all_mm": _stats(err.ravel().tolist()),
            "off_mushrooms_mm": _stats(err[~under].ravel().tolist())}


def run_rough(args: argparse.Namespace, cfg: PerceptionConfig, colour: bool) -> dict[str, object]:
    d_min = HarvestConfig().min_cap_diameter_m
    ready_truth = ready_found = ready_marked = ready_marked_ok = 0
    pins = pins_detected = pins_ready = 0
    false_all = false_clump = 0
    sunk_truth = sunk_found = 0
    apex, axis, diam, apex_sunk, axis_sunk, diam_sunk = [], [], [], [], [], []
    per_bed, casing_all, casing_off = [], [], []
    for b in range(args.beds):
        seed = args.first_seed + b
        scene = generate_bed(args.n, seed, casing="rough", pins=args.pins)
        t0 = time.perf_counter()
        result = scan(scene, cfg, seed, colour)
        wall = time.perf_counter() - t0
        dets = result.detections
        ev = evaluate(dets, scene)
        truth = {m.id: m for m in scene.mushrooms}
        # evaluate's matches name the mushroom; find the detection each matched (the same Hungarian)
        det_of = _matched_detections(dets, scene)
        t = _terms(scene.bed.casing, scene.bed.size)
        n_false = n_false_clump = 0
        for j, d in enumerate(dets):
            if j in det_of.values():
                continue
            n_false += 1
            if len(t.centre) and np.min(np.linalg.norm(t.centre - d.apex[:2], axis=1)) < scene.bed.casing.clump_size_m:
                n_false_clump += 1
        false_all += n_false
        false_clump += n_false_clump
        matches = {m.mushroom_id: m for m in ev.matches}
        bed_ready = bed_found = 0
        for m in scene.mushrooms:
            j = det_of.get(m.id)
            if m.cap_diameter >= d_min:
                ready_truth += 1
                bed_ready += 1
                sunk = sink_depth_m(scene.bed, m) > 0.0
                sunk_truth += sunk
                if j is not None and dets[j].ready:
                    ready_found += 1
                    bed_found += 1
                    sunk_found += sunk
                if j is not None:
                    mt = matches[m.id]
                    (apex_sunk if sunk else apex).append(mt.apex_error_mm)
                    (axis_sunk if sunk else axis).append(mt.axis_error_deg)
                    (diam_sunk if sunk else diam).append(mt.cap_diameter_error_mm)
            else:
                pins += 1
                pins_detected += j is not None
                pins_ready += j is not None and dets[j].ready
        for j, d in enumerate(dets):
            if d.ready:
                ready_marked += 1
                ids = [i for i, jj in det_of.items() if jj == j]
                ready_marked_ok += bool(ids) and truth[ids[0]].cap_diameter >= d_min
        cas = casing_error(result, scene)
        casing_all.append(cas["all_mm"]["median"])
        casing_off.append(cas["off_mushrooms_mm"]["median"])
        per_bed.append({"seed": seed, "mushrooms": len(scene.mushrooms), "ready_truth": bed_ready,
                        "ready_found": bed_found, "detections": len(dets), "ready_marked": sum(d.ready for d in dets),
                        "false": n_false, "false_on_clump": n_false_clump, "casing": cas,
                        "ground": type(result.ground).__name__, "wall_s": round(wall, 2),
                        "estimation_s": round(result.times_s["estimation"], 3)})
        part = "rough" if colour else "geometry"
        print(f"{part} bed {b + 1}/{args.beds} seed {seed}: ready {bed_found}/{bed_ready}, "
              f"{len(dets)} detections, {n_false} false ({n_false_clump} on clumps), {wall:.1f} s", flush=True)
    recall = ready_found / ready_truth if ready_truth else None
    precision = ready_marked_ok / ready_marked if ready_marked else None
    all_apex, all_axis = apex + apex_sunk, axis + axis_sunk
    out = {
        "beds": args.beds, "first_seed": args.first_seed, "harvest_caps_per_bed": args.n, "pins_per_bed": args.pins,
        "colour": colour, "min_cap_diameter_m": d_min,
        "ready_caps": ready_truth, "ready_found": ready_found,
        "ready_recall": None if recall is None else round(recall, 4),
        "ready_marked": ready_marked, "ready_marked_correct": ready_marked_ok,
        "ready_precision": None if precision is None else round(precision, 4),
        "apex_error_mm": _stats(all_apex), "axis_error_deg": _stats(all_axis),
        "cap_diameter_error_mm": _stats(diam + diam_sunk),
        "partly_sunk": {"caps": sunk_truth, "found": sunk_found, "apex_error_mm": _stats(apex_sunk),
                        "axis_error_deg": _stats(axis_sunk), "cap_diameter_error_mm": _stats(diam_sunk)},
        "false_detections": false_all, "false_on_clumps": false_clump,
        "pins_and_buttons": {"n": pins, "detected": pins_detected, "marked_ready": pins_ready},
        "perceived_casing_median_error_mm": {"all": _stats(casing_all), "off_mushrooms": _stats(casing_off)},
        "per_bed": per_bed,
    }
    out["meets_acceptance"] = bool(
        recall is not None and recall >= ACCEPT["ready_recall"] and precision is not None
        and precision >= ACCEPT["ready_precision"] and out["apex_error_mm"]["median"] is not None
        and out["apex_error_mm"]["median"] <= ACCEPT["apex_median_mm"]
        and out["axis_error_deg"]["median"] <= ACCEPT["axis_median_deg"] and false_clump == 0 and pins_ready == 0)
    return out


def _matched_detections(dets: list, scene: Scene) -> dict[int, int]:
    """Mushroom id -> index of the detection matched to it (``metrics.evaluate``'s matching)."""
    from scipy.optimize import linear_sum_assignment

    from mushroom_harvest.perception.metrics import MATCH_RADIUS_M

    if not dets or not scene.mushrooms:
        return {}
    gt = np.array([m.apex for m in scene.mushrooms])
    est = np.array([d.apex for d in dets])
    dist = np.linalg.norm(gt[:, None, :] - est[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(np.where(dist <= MATCH_RADIUS_M, dist, 1e3))
    return {scene.mushrooms[i].id: int(j) for i, j in zip(rows, cols, strict=True) if dist[i, j] <= MATCH_RADIUS_M}


def run_flat(args: argparse.Namespace, cfg: PerceptionConfig) -> dict[str, object]:
    today = {b["seed"]: b for b in json.loads(TODAY.read_text())["per_bed"]} if TODAY.is_file() else {}
    matches, n_truth, n_det, per_bed = [], 0, 0, []
    for b in range(args.flat_beds):
        seed = 1000 + b
        n = int(np.random.default_rng(seed).integers(5, 13))
        scene = generate_bed(n, seed)
        result = scan(scene, cfg, seed, colour=True)
        ev = evaluate(result.detections, scene)
        matches += ev.matches
        n_truth += n
        n_det += ev.n_detections
        now = {"seed": seed, "n": n, "detections": ev.n_detections, "matched": len(ev.matches),
               "worst_apex_mm": round(max((m.apex_error_mm for m in ev.matches), default=0.0), 3),
               "worst_axis_deg": round(max((m.axis_error_deg for m in ev.matches), default=0.0), 3),
               "ground": type(result.ground).__name__, "perceived_casing": result.perceived_bed(Bed()).casing.kind}
        was = today.get(seed)
        per_bed.append({"now": now, "today": None if was is None else
                        {k: was[k] for k in ("detections", "matched", "worst_apex_mm", "worst_axis_deg")}})
        print(f"flat bed {b + 1}/{args.flat_beds} seed {seed}: {len(ev.matches)}/{n} matched, {ev.n_detections} "
              f"detections (today {was and was['matched']}/{was and was['detections']})", flush=True)
    no_worse = all(p["today"] is None or (p["now"]["matched"] >= p["today"]["matched"]
                                          and p["now"]["detections"] - p["now"]["matched"]
                                          <= p["today"]["detections"] - p["today"]["matched"])
                   for p in per_bed)
    return {"beds": args.flat_beds, "first_seed": 1000, "mushrooms": n_truth, "detections": n_det,
            "recall": round(len(matches) / max(n_truth, 1), 4), "precision": round(len(matches) / max(n_det, 1), 4),
            "apex_error_mm": _stats([m.apex_error_mm for m in matches]),
            "axis_error_deg": _stats([m.axis_error_deg for m in matches]),
            "cap_diameter_error_mm": _stats([m.cap_diameter_error_mm for m in matches]),
            "matched_and_false_no_worse_than_today": no_worse, "per_bed": per_bed}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--beds", type=int, default=8)
    ap.add_argument("--first-seed", type=int, default=7000)
    ap.add_argument("--n", type=int, default=8, help="harvest-size caps per rough bed")
    ap.add_argument("--pins", type=int, default=10, help="pins and small buttons per rough bed")
    ap.add_argument("--flat-beds", type=int, default=8)
    ap.add_argument("--parts", default="rough,geometry,flat")
    ap.add_argument("--out", default="benchmarks/results/perception_rough.json")
    args = ap.parse_args()
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    cfg = PerceptionConfig()
    t0 = time.perf_counter()
    out: dict[str, object] = {
        "benchmark": "perception_rough", "acceptance": ACCEPT,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "note": "2 cores shared with other jobs: wall-clock times are noisy"}}
    if "rough" in parts:
        out["rough"] = run_rough(args, cfg, colour=True)
    if "geometry" in parts:
        out["rough_geometry_only"] = run_rough(args, cfg, colour=False)
    if "flat" in parts:
        out["flat"] = run_flat(args, cfg)
    out["benchmark_wall_s"] = round(time.perf_counter() - t0, 1)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    for key in ("rough", "rough_geometry_only"):
        if key in out:
            r = out[key]
            print(f"{key}: ready recall {r['ready_recall']} precision {r['ready_precision']}  apex median "
                  f"{r['apex_error_mm']['median']} mm  axis median {r['axis_error_deg']['median']} deg  false "
                  f"{r['false_detections']} ({r['false_on_clumps']} on clumps)  pins ready "
                  f"{r['pins_and_buttons']['marked_ready']}  meets acceptance {r['meets_acceptance']}")
    if "flat" in out:
        f = out["flat"]
        print(f"flat: recall {f['recall']} precision {f['precision']}  apex {f['apex_error_mm']}  axis "
              f"{f['axis_error_deg']}  no worse than today {f['matched_and_false_no_worse_than_today']}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
