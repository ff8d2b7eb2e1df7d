"""Perception quality and cost over many generated beds (JSON out).

    .venv/bin/python benchmarks/perception.py [--beds 40] [--views 6] [--no-noise] [--arc-deg 360]
        [--out benchmarks/results/perception.json]

Each bed is ``generate_bed(n, seed)`` with n drawn from 5-12 (touching clusters included, tilts up
to 8 deg), scanned by the simulated D435-class camera (noise on unless ``--no-noise``), with the
default kinematic pose errors, ICP, TSDF fusion and pose estimation (``perception.commands``).
Reported, for all mushrooms and separately for single ones and those in clusters (caps within
2 mm of another's): recall; apex, axis and cap diameter errors as median and 95th percentile;
overall precision; the axis error a vertical guess would have (the baseline the estimate must
beat); the camera-pose error left after ICP at the bed centre; wall-clock and CPU time per stage.
Wall-clock times on a shared 2-core machine are noisy: the CPU times say what the work costs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from mushroom_harvest.perception import PerceptionConfig
from mushroom_harvest.perception.metrics import evaluate, in_clusters
from mushroom_harvest.perception.perceive import STAGES, scan_scene
from mushroom_harvest.perception.scan import pose_error
from mushroom_harvest.scene import generate_bed


def _stats(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "median": None, "p95": None, "max": None}
    v = np.asarray(values, dtype=float)
    return {"n": int(v.size), "median": round(float(np.median(v)), 4), "p95": round(float(np.percentile(v, 95)), 4),
            "max": round(float(v.max()), 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--beds", type=int, default=40)
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--no-noise", action="store_true")
    ap.add_argument("--arc-deg", type=float, default=None, help="azimuth span of the scan arc (default: 360)")
    ap.add_argument("--out", default="benchmarks/results/perception.json")
    args = ap.parse_args()
    cfg = PerceptionConfig()
    if args.no_noise:
        cfg = cfg.replace(noise={"model": "none"})
    if args.arc_deg is not None:
        cfg = cfg.replace(scan={"arc_deg": args.arc_deg})
    groups = {"all": [], "single": [], "cluster": []}
    gt_count = {"all": 0, "single": 0, "cluster": 0}
    n_det = n_matched = 0
    times = {s: [] for s in (*STAGES, "total")}
    cpu = {s: [] for s in (*STAGES, "total")}
    pose_mm, per_bed = [], []
    t_start = time.perf_counter()
    for b in range(args.beds):
        seed = args.first_seed + b
        n = int(np.random.default_rng(seed).integers(5, 13))
        scene = generate_bed(n, seed)
        result = scan_scene(scene, cfg, seed=seed, views=args.views)
        ev = evaluate(result.detections, scene)
        flags = in_clusters(scene.mushrooms)
        gt_count["all"] += n
        gt_count["cluster"] += sum(flags)
        gt_count["single"] += n - sum(flags)
        n_det += ev.n_detections
        n_matched += len(ev.matches)
        for m in ev.matches:
            for g in ("all", "cluster" if m.in_cluster else "single"):
                groups[g].append(m)
        for s in STAGES:
            times[s].append(result.times_s[s])
            cpu[s].append(result.cpu_s[s])
        times["total"].append(result.total_s)
        cpu["total"].append(sum(result.cpu_s.values()))
        centre = np.array([0.0, 0.0, scene.bed.casing_height + 0.04])
        pose_mm += [1e3 * pose_error(p, f.true_pose, centre)[1]
                    for p, f in zip(result.poses, result.frames, strict=True)]
        per_bed.append({"seed": seed, "n": n, "clustered": int(sum(flags)), "detections": ev.n_detections,
                        "matched": len(ev.matches), "total_s": round(result.total_s, 3),
                        "worst_apex_mm": round(max((m.apex_error_mm for m in ev.matches), default=0.0), 3),
                        "worst_axis_deg": round(max((m.axis_error_deg for m in ev.matches), default=0.0), 3)})
        print(f"bed {b + 1}/{args.beds} seed {seed}: {len(ev.matches)}/{n} matched, {ev.n_detections} detections, "
              f"{result.total_s:.2f} s", flush=True)

    def summary(g: str) -> dict[str, object]:
        ms = groups[g]
        return {"mushrooms": gt_count[g], "matched": len(ms),
                "recall": round(len(ms) / gt_count[g], 4) if gt_count[g] else None,
                "apex_error_mm": _stats([m.apex_error_mm for m in ms]),
                "axis_error_deg": _stats([m.axis_error_deg for m in ms]),
                "cap_diameter_error_mm": _stats([m.cap_diameter_error_mm for m in ms]),
                "vertical_axis_baseline_deg": _stats([m.tilt_deg for m in ms])}

    out = {
        "benchmark": "perception", "beds": args.beds, "first_seed": args.first_seed, "views": args.views,
        "arc_deg": cfg.scan.arc_deg,
        "noise": not args.no_noise, "mushrooms_per_bed": [5, 12],
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "note": "2 cores shared with other jobs: wall-clock times are noisy"},
        "precision": round(n_matched / n_det, 4) if n_det else None, "detections": n_det,
        "false_positives": n_det - n_matched,
        "all": summary("all"), "single": summary("single"), "cluster": summary("cluster"),
        "camera_pose_error_after_icp_mm": _stats(pose_mm),
        "wall_s": {k: _stats(v) for k, v in times.items()}, "cpu_s": {k: _stats(v) for k, v in cpu.items()},
        "per_bed": per_bed, "benchmark_wall_s": round(time.perf_counter() - t_start, 1),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    a = out["all"]
    print(f"recall {a['recall']} precision {out['precision']}  apex {a['apex_error_mm']}  axis {a['axis_error_deg']}  "
          f"diameter {a['cap_diameter_error_mm']}  total {out['wall_s']['total']}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
