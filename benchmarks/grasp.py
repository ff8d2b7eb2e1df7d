"""Grasp success on held-out generated beds, VGN against the analytic detector (JSON out).

    .venv/bin/python benchmarks/grasp.py [--singles 40] [--cluster-beds 15] [--checkpoint PATH]
        [--out benchmarks/results/grasp.json]

Each bed goes through the pipeline the harvesting loop runs: the perception scan
(``scan_scene``, noise on), a detector's ranked grasps on its fusion and detections, and target
selection (``select_target``). The chosen grasp is then executed in a fresh simulation of the
true bed (``grasping.trial``: approach checked for collisions, close at exactly f_safe, the
root released, lift 5 cm, hold 0.2 s). A trial succeeds when the gripper closes, holds and
lifts the *target* cap without the measured squeeze exceeding f_safe (10% solver tolerance).

- singles: beds of one mushroom (``generate_bed(1, seed)``, seeds from ``--first-seed``); the
  target is whatever ``select_target`` picks (no grasp selected = a failure);
- clusters: beds of 6-10 mushrooms; every mushroom whose cap comes within 2 mm of another's
  (``perception.metrics.in_clusters``) is a target in turn: ``select_target`` restricted to the
  detection matched to it (none = a failure).

The held-out seeds start at 50_000 (the training data draws its bed seeds from
``SeedSequence([seed, k])``). Also measured: VGN's forward pass on one 40^3 grid on this CPU
(median of 20, after a warm-up) and the whole ``detect`` call of each detector. VGN runs twice:
at VGN's quality threshold 0.9 and at ``--low-threshold`` (0.5).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mushroom_harvest.config import Config
from mushroom_harvest.grasping import make_detector, select_target
from mushroom_harvest.grasping.trial import OUTCOMES, GraspTrialSim
from mushroom_harvest.grasping.vgn import SHIPPED_CHECKPOINT, VgnDetector, VgnSettings, predict
from mushroom_harvest.perception.estimate import Detection
from mushroom_harvest.perception.metrics import in_clusters
from mushroom_harvest.perception.perceive import scan_scene
from mushroom_harvest.scene import Scene, generate_bed

MATCH_M = 0.015


def wilson(k: int, n: int, z: float = 1.96) -> list[float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return [0.0, 1.0]
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(float(centre - half), 4), round(float(centre + half), 4)]


def match(scene: Scene, detections: Sequence[Detection]) -> dict[int, int]:
    """Ground-truth mushroom id -> index of the detection whose apex is nearest (within 15 mm)."""
    out = {}
    for m in scene.mushrooms:
        if not detections:
            break
        d = [float(np.linalg.norm(np.asarray(x.apex) - m.apex)) for x in detections]
        if min(d) <= MATCH_M:
            out[m.id] = int(np.argmin(d))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--singles", type=int, default=40)
    ap.add_argument("--cluster-beds", type=int, default=15)
    ap.add_argument("--first-seed", type=int, default=50_000)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--low-threshold", type=float, default=0.5,
                    help="VGN also run at this quality threshold (VGN's own: 0.9)")
    ap.add_argument("--out", default="benchmarks/results/grasp.json")
    args = ap.parse_args()
    cfg = Config()
    detectors = {"vgn": make_detector("vgn", args.checkpoint, cfg), "analytic": make_detector("analytic", cfg=cfg)}
    low = VgnDetector.from_checkpoint(args.checkpoint, cfg, VgnSettings(threshold=args.low_threshold))
    detectors[f"vgn_threshold_{args.low_threshold:g}"] = low
    rows: list[dict[str, object]] = []
    detect_s: dict[str, list[float]] = {k: [] for k in detectors}
    grids = []
    beds = [("single", generate_bed(1, seed=args.first_seed + i), args.first_seed + i) for i in range(args.singles)]
    rng = np.random.default_rng(args.first_seed)
    seed = args.first_seed + 10_000
    while sum(1 for b in beds if b[0] == "cluster") < args.cluster_beds:
        scene = generate_bed(int(rng.integers(6, 11)), seed=seed)
        if any(in_clusters(scene.mushrooms)):
            beds.append(("cluster", scene, seed))
        seed += 1
    t0 = time.perf_counter()
    for group, scene, s in beds:
        res = scan_scene(scene, seed=s)
        grids.append(res.fusion.vgn.grid)
        matched = match(scene, res.detections)
        if group == "single":
            targets = [(scene.mushrooms[0].id, None)]
        else:
            targets = [(m.id, matched.get(m.id, -1)) for m, c in zip(scene.mushrooms, in_clusters(scene.mushrooms),
                                                                     strict=True) if c]
        with GraspTrialSim(scene, cfg) as trials:
            for name, det in detectors.items():
                t = time.perf_counter()
                grasps = det.detect(res.fusion, res.detections)
                detect_s[name].append(time.perf_counter() - t)
                for gt_id, det_index in targets:
                    row: dict[str, object] = {"group": group, "seed": s, "detector": name, "target_id": gt_id,
                                              "mushrooms": len(scene.mushrooms), "grasps": len(grasps)}
                    if det_index == -1:
                        row.update(outcome="not_detected", success=False)
                        rows.append(row)
                        continue
                    sel = select_target(grasps, res.detections, mushroom_index=det_index)
                    if sel is None:
                        row.update(outcome="no_grasp", success=False)
                        rows.append(row)
                        continue
                    out = trials.run(sel.grasp)
                    chosen = [k for k, v in matched.items() if v == sel.mushroom_index]
                    on_target = out.mushroom_id == gt_id and (group == "cluster" or chosen == [gt_id])
                    row.update(outcome=out.outcome if (on_target or not out.success) else "wrong_mushroom",
                               success=bool(out.success and on_target), quality=round(sel.grasp.quality, 4),
                               distance_mm=round(sel.distance_m * 1e3, 3), width_m=round(sel.grasp.width, 4),
                               peak_force_N=round(out.peak_force_N, 4),
                               offset_mm=round(float(np.linalg.norm((sel.grasp.position - scene.by_id(gt_id).apex)[:2]))
                                               * 1e3, 3))
                    rows.append(row)
        print(f"{group} seed {s}: " + ", ".join(f"{r['detector']} {r['outcome']}" for r in rows
                                                   if r["seed"] == s), flush=True)
    wall = time.perf_counter() - t0

    vgn = detectors["vgn"]
    assert isinstance(vgn, VgnDetector)
    predict(vgn.net, grids[0])
    fwd = []
    for g in grids[:20] * (1 + 20 // max(len(grids), 1)):
        t = time.perf_counter()
        predict(vgn.net, g)
        fwd.append(time.perf_counter() - t)
        if len(fwd) >= 20:
            break
    summary: dict[str, object] = {}
    for name in detectors:
        for group in ("single", "cluster"):
            r = [x for x in rows if x["detector"] == name and x["group"] == group]
            k = sum(bool(x["success"]) for x in r)
            counts = {o: sum(x["outcome"] == o for x in r) for o in (*OUTCOMES, "wrong_mushroom", "no_grasp",
                                                                     "not_detected")}
            summary[f"{name}_{group}"] = {"trials": len(r), "successes": k,
                                          "success_rate": round(k / len(r), 4) if r else None,
                                          "wilson95": wilson(k, len(r)),
                                          "outcomes": {o: c for o, c in counts.items() if c}}
    result = {
        "benchmark": "grasp", "summary": summary,
        "targets": {"single": 0.95, "cluster": 0.90},
        "vgn_forward_ms": {"median": round(1e3 * float(np.median(fwd)), 2), "min": round(1e3 * float(np.min(fwd)), 2),
                           "n": len(fwd), "threads": torch.get_num_threads()},
        "detect_ms": {k: {"median": round(1e3 * float(np.median(v)), 2), "max": round(1e3 * float(np.max(v)), 2)}
                      for k, v in detect_s.items()},
        "checkpoint": str(args.checkpoint or SHIPPED_CHECKPOINT.name),
        "checkpoint_train": {k: v for k, v in vgn.record.items() if k != "history"},
        "vgn_settings": vgn.settings.__dict__,
        "beds": {"single": args.singles, "cluster": args.cluster_beds, "first_seed": args.first_seed},
        "wall_s": round(wall, 1), "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "trials": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps({"summary": summary, "vgn_forward_ms": result["vgn_forward_ms"],
                      "detect_ms": result["detect_ms"]}, indent=2))


if __name__ == "__main__":
    main()
