"""``mushroom-harvest detect`` on generated data passed in through files (JSON out).

    nice -n 10 .venv/bin/python benchmarks/detect.py [--beds 6] [--parts acceptance,large,million,robust]
        [--out benchmarks/results/detect.json]

Parts:

- ``acceptance``: ``--beds`` generated beds of 5-12 mushrooms (30 cm, clusters, tilts up to 8 deg)
  rendered by the simulated D435 with its noise model and the kinematic pose errors
  (``synthetic.record_scene``), moved by a random rigid transform, written as recording folders
  with 16-bit PNG depth and pose translations in millimetres, and detected with ``--units mm``.
  Errors are measured in the input frame (the truth moved by the same transform), against the
  perception issue's thresholds (recall, precision >= 0.98; apex median <= 2 mm, p95 <= 5 mm;
  axis median <= 3 deg; cap diameter median <= 2 mm). ``scan`` on the same beds is the baseline.
- ``large``: a 60 cm bed of 55 mushrooms with caps of 20-80 mm, surveyed by 12 views (4 arcs),
  as a recording in the same way.
- ``million``: the large bed's views back-projected through their true poses (a registered,
  unfused multi-view cloud with the camera noise), subsampled to 2,000,000 points, moved, written
  as a binary PLY in millimetres, and run as a separate ``mushroom-harvest detect`` process under
  ``/usr/bin/time -v`` (its wall time and maximum resident set size are the numbers).
- ``robust``: registered clouds of 30 cm beds with what real data has: 2% uniform outliers; holes
  (stems unseen and 8 random 25 mm discs of the cloud cut out); an uneven casing (a 4 mm tilt across
  the bed plus a +-3 mm wave, each mushroom carried with the casing under it); caps of 20-80 mm;
  open caps (height 0.22-0.30 of the diameter); pressed neighbours (gaps 0.1-0.5 mm, 70% in clusters).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from mushroom_harvest.perception import PerceptionConfig
from mushroom_harvest.perception.bedframe import apply
from mushroom_harvest.perception.detect import detect, peak_rss_mb
from mushroom_harvest.perception.inputs import write_cloud, write_recording
from mushroom_harvest.perception.metrics import evaluate
from mushroom_harvest.perception.perceive import scan_scene
from mushroom_harvest.perception.synthetic import (
    moved_frames,
    moved_spec,
    random_rigid,
    raw_cloud,
    record_scene,
    segmented_cloud,
)
from mushroom_harvest.scene import Scene, generate_bed

THRESHOLDS = {"recall": 0.98, "precision": 0.98, "apex_median_mm": 2.0, "apex_p95_mm": 5.0,
              "axis_median_deg": 3.0, "diameter_median_mm": 2.0}


def _stats(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "median": None, "p95": None, "max": None}
    v = np.asarray(values, dtype=float)
    return {"n": int(v.size), "median": round(float(np.median(v)), 4), "p95": round(float(np.percentile(v, 95)), 4),
            "max": round(float(v.max()), 4)}


def _summary(evs: list, n_truth: int, n_det: int) -> dict[str, object]:
    matches = [m for ev in evs for m in ev.matches]
    out = {"n_mushrooms": n_truth, "n_detections": n_det, "n_matched": len(matches),
           "recall": round(len(matches) / max(n_truth, 1), 4), "precision": round(len(matches) / max(n_det, 1), 4),
           "apex_error_mm": _stats([m.apex_error_mm for m in matches]),
           "axis_error_deg": _stats([m.axis_error_deg for m in matches]),
           "cap_diameter_error_mm": _stats([m.cap_diameter_error_mm for m in matches])}
    a, x, d = out["apex_error_mm"], out["axis_error_deg"], out["cap_diameter_error_mm"]
    out["meets_scan_thresholds"] = bool(
        matches and out["recall"] >= THRESHOLDS["recall"] and out["precision"] >= THRESHOLDS["precision"]
        and a["median"] <= THRESHOLDS["apex_median_mm"] and a["p95"] <= THRESHOLDS["apex_p95_mm"]
        and x["median"] <= THRESHOLDS["axis_median_deg"] and d["median"] <= THRESHOLDS["diameter_median_mm"])
    return out


def truth_in(scene: Scene, t: np.ndarray) -> Scene:
    """The scene moved into the input frame (for errors measured there)."""
    return Scene(scene.bed, tuple(moved_spec(m, t) for m in scene.mushrooms))


def _evaluate_input_frame(result, scene: Scene, t: np.ndarray):
    """Detections in the input frame against the truth moved there. ``metrics.evaluate`` flags
    clusters in plan (x, y), which only the bed frame has; the errors do not depend on it."""
    return evaluate(result.detections_input, truth_in(scene, t))


def part_acceptance(beds: int, tmp: Path) -> dict[str, object]:
    cfg = PerceptionConfig()
    evs, scan_evs, n_truth, n_det, n_det_scan, per_bed = [], [], 0, 0, 0, []
    for b in range(beds):
        seed = 1000 + b
        n = int(np.random.default_rng(seed).integers(5, 13))
        scene = generate_bed(n, seed)
        frames = record_scene(scene, cfg, seed)
        t = random_rigid(np.random.default_rng([seed, 7]), 1.0)
        folder = tmp / f"acc{b}"
        write_recording(folder, moved_frames(frames, t), units="mm")
        result = detect(folder, "mm", cfg, seed)
        ev = _evaluate_input_frame(result, scene, t)
        t0 = time.perf_counter()
        scanned = scan_scene(scene, cfg, seed=seed)
        scan_wall = time.perf_counter() - t0
        sev = evaluate(scanned.detections, scene)
        evs.append(ev)
        scan_evs.append(sev)
        n_truth += n
        n_det += ev.n_detections
        n_det_scan += sev.n_detections
        per_bed.append({"seed": seed, "n": n, "recall": round(ev.recall, 4), "precision": round(ev.precision, 4),
                        "detect_s": {k: round(v, 3) for k, v in result.times_s.items()},
                        "detect_total_s": round(result.total_s, 3),
                        "scan_total_s": round(scanned.total_s, 3), "scan_wall_s": round(scan_wall, 3),
                        "up_from": result.frame.up_from})
        print(f"acceptance bed {b}: {n} mushrooms, recall {ev.recall:.3f} precision {ev.precision:.3f}, "
              f"detect {result.total_s:.1f} s", flush=True)
    det_total = float(np.sum([p["detect_total_s"] for p in per_bed]))
    scan_total = float(np.sum([p["scan_total_s"] for p in per_bed]))
    return {"beds": beds, "input": "recording folders: 16-bit PNG mm depth, poses in mm, random rigid transform",
            "detect": _summary(evs, n_truth, n_det), "scan_baseline": _summary(scan_evs, n_truth, n_det_scan),
            "detect_over_scan_time": round(det_total / max(scan_total, 1e-9), 3), "per_bed": per_bed}


LARGE = {"n": 55, "seed": 21, "size": (0.6, 0.6), "cap_diameter_m": (0.02, 0.08)}


def large_scene() -> Scene:
    return generate_bed(LARGE["n"], LARGE["seed"], size=LARGE["size"], cap_diameter_m=LARGE["cap_diameter_m"])


def _by_size(ev, scene: Scene) -> dict[str, object]:
    got = {m.mushroom_id for m in ev.matches}
    bins = [(0.02, 0.03), (0.03, 0.05), (0.05, 0.081)]
    out = {}
    for lo, hi in bins:
        ids = [m.id for m in scene.mushrooms if lo <= m.cap_diameter < hi]
        out[f"{1e3 * lo:.0f}-{1e3 * hi:.0f} mm"] = {"n": len(ids), "recall": round(
            sum(i in got for i in ids) / max(len(ids), 1), 4)}
    return out


def part_large(tmp: Path) -> tuple[dict[str, object], list]:
    cfg = PerceptionConfig()
    scene = large_scene()
    t0 = time.perf_counter()
    frames = record_scene(scene, cfg, LARGE["seed"], views=12)
    render_s = time.perf_counter() - t0
    t = random_rigid(np.random.default_rng([LARGE["seed"], 7]), 1.0)
    folder = tmp / "large"
    write_recording(folder, moved_frames(frames, t), units="mm")
    result = detect(folder, "mm", cfg, LARGE["seed"])
    ev = _evaluate_input_frame(result, scene, t)
    print(f"large: recall {ev.recall:.3f} precision {ev.precision:.3f}, detect {result.total_s:.1f} s", flush=True)
    return {"bed": {**LARGE, "views": len(frames)}, "render_s": round(render_s, 2),
            "detect": _summary([ev], len(scene.mushrooms), ev.n_detections), "recall_by_cap_size": _by_size(ev, scene),
            "times_s": {k: round(v, 3) for k, v in result.times_s.items()}, "total_s": round(result.total_s, 3),
            "peak_rss_mb_of_benchmark_process": round(peak_rss_mb(), 1)}, frames


def part_million(frames: list, tmp: Path, n_points: int = 2_000_000) -> dict[str, object]:
    scene = large_scene()
    pts = raw_cloud(frames, registered=True)
    rng = np.random.default_rng(5)
    if len(pts) > n_points:
        pts = pts[rng.choice(len(pts), n_points, replace=False)]
    t = random_rigid(np.random.default_rng([LARGE["seed"], 8]), 1.0)
    ply = tmp / "million.ply"
    write_cloud(ply, apply(t, pts), units="mm")
    truth_path = tmp / "large.yaml"
    scene.save(truth_path)
    tt = t.copy()
    tt[:3, 3] *= 1000.0
    (tmp / "T.json").write_text(json.dumps(tt.tolist()))
    out = tmp / "million_out"
    cmd = ["/usr/bin/time", "-v", sys.executable, "-c", "from mushroom_harvest.cli import main; main()", "detect",
           str(ply), "--units", "mm", "--truth", str(truth_path), "--truth-transform", str(tmp / "T.json"),
           "--out", str(out)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr).group(1))
    metrics = json.loads((out / "metrics.json").read_text())
    summary = {k: metrics[k] for k in ("n_mushrooms", "n_detections", "n_matched", "recall", "precision",
                                       "apex_error_mm", "axis_error_deg", "cap_diameter_error_mm")}
    print(f"million: {len(pts)} points, wall {wall:.1f} s, max RSS {rss_kb / 1024:.0f} MiB", flush=True)
    return {"n_points": len(pts), "file": "binary PLY, mm, random rigid transform",
            "process_wall_s": round(wall, 2), "max_rss_mib": round(rss_kb / 1024.0, 1),
            "under_30_s": wall < 30.0, "under_4_gb": rss_kb * 1024 < 4 * 1024**3,
            "stage_times_s": metrics["processing"]["times_s"], "cpu_s": metrics["processing"]["cpu_s"],
            "n_used_after_downsample": metrics["processing"]["n_used"], "voxel_m": metrics["processing"]["voxel_m"],
            "metrics": summary, "command": " ".join([*cmd[2:4], "detect", "million.ply", "--units", "mm", "..."])}


def _casing_height(xy: np.ndarray, size: float) -> np.ndarray:
    """The uneven casing of the ``robust`` part: a 4 mm tilt across the bed and a +-3 mm wave."""
    return 0.004 * xy[:, 0] / size + 0.003 * np.sin(2 * np.pi * xy[:, 0] / 0.25) * np.cos(2 * np.pi * xy[:, 1] / 0.3)


def robust_cloud(kind: str, seed: int) -> tuple[np.ndarray, Scene]:
    """A registered cloud (world frame) and its truth for one robustness case."""
    kw: dict[str, object] = {}
    n = 10
    if kind == "sizes_20_80mm":
        kw = {"cap_diameter_m": (0.02, 0.08)}
        n = 9
    elif kind == "open_caps":
        kw = {"cap_height_ratio": (0.22, 0.30)}
    elif kind == "pressed":
        kw = {"touch_gap_m": (0.0001, 0.0005), "cluster_probability": 0.7}
        n = 12
    scene = generate_bed(n, seed, **kw)
    cfg = PerceptionConfig()
    frames = record_scene(scene, cfg, seed)
    pts, ids = segmented_cloud(frames)
    rng = np.random.default_rng([seed, 3])
    casing_id = int(np.bincount(ids[ids >= 0]).argmax())
    if kind == "outliers":
        lo, hi = pts.min(axis=0) - 0.05, pts.max(axis=0) + 0.05
        pts = np.vstack([pts, rng.uniform(lo, hi, (int(0.02 * len(pts)), 3))])
    elif kind == "holes":
        keep = np.ones(len(pts), dtype=bool)
        for k, m in enumerate(scene.mushrooms):   # the stems: nothing seen under the caps
            mine = ids == casing_id + 1 + k
            keep &= ~(mine & ((pts - m.position) @ m.axis < m.stem_height - 0.001))
        centres = rng.uniform(-0.12, 0.12, (8, 2))
        for c in centres:
            keep &= np.linalg.norm(pts[:, :2] - c, axis=1) > 0.0125
        pts = pts[keep]
    elif kind == "uneven_casing":
        size = scene.bed.size[0]
        casing = ids == casing_id
        pts = pts.copy()
        pts[casing, 2] += _casing_height(pts[casing, :2], size)
        specs = []
        for k, m in enumerate(scene.mushrooms):
            dz = float(_casing_height(np.asarray(m.position)[None, :2], size)[0])
            pts[ids == casing_id + 1 + k, 2] += dz
            specs.append(replace(m, position=(m.position[0], m.position[1], m.position[2] + dz)))
        scene = Scene(scene.bed, tuple(specs))
    return pts, scene


ROBUST_CASES = ("outliers", "holes", "uneven_casing", "sizes_20_80mm", "open_caps", "pressed")


def part_robust(tmp: Path, seeds: tuple[int, ...] = (31, 32)) -> dict[str, object]:
    cfg = PerceptionConfig()
    out: dict[str, object] = {}
    for kind in ROBUST_CASES:
        evs, n_truth, n_det, times = [], 0, 0, []
        for seed in seeds:
            pts, scene = robust_cloud(kind, seed)
            t = random_rigid(np.random.default_rng([seed, 9]), 1.0)
            ply = tmp / f"{kind}{seed}.ply"
            write_cloud(ply, apply(t, pts), units="mm")
            result = detect(ply, "mm", cfg, seed)
            ev = _evaluate_input_frame(result, scene, t)
            evs.append(ev)
            n_truth += len(scene.mushrooms)
            n_det += ev.n_detections
            times.append(result.total_s)
        out[kind] = {**_summary(evs, n_truth, n_det), "beds": len(seeds),
                     "mean_total_s": round(float(np.mean(times)), 2)}
        print(f"robust {kind}: recall {out[kind]['recall']} precision {out[kind]['precision']} "
              f"apex {out[kind]['apex_error_mm']['median']} mm", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--beds", type=int, default=6)
    ap.add_argument("--parts", default="acceptance,large,million,robust")
    ap.add_argument("--out", default="benchmarks/results/detect.json")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    results: dict[str, object] = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
                                  "thresholds": THRESHOLDS}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="detect-bench-") as d:
        tmp = Path(d)
        if "acceptance" in parts:
            results["acceptance"] = part_acceptance(args.beds, tmp)
        frames = None
        if "large" in parts or "million" in parts:
            results["large"], frames = part_large(tmp)
        if "million" in parts:
            results["million"] = part_million(frames, tmp)
        if "robust" in parts:
            results["robust"] = part_robust(tmp)
    results["benchmark_wall_s"] = round(time.perf_counter() - t0, 1)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
