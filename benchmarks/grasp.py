"""Grasp success on held-out generated beds: the analytic detector, the shipped VGN checkpoint and
VGN's published network (JSON out).

    .venv/bin/python benchmarks/grasp.py [--singles 40] [--cluster-beds 15] [--checkpoint PATH]
        [--weights PATH_TO_VGN_CONV_PTH] [--out benchmarks/results/grasp.json]

Each bed goes through the pipeline the harvesting loop runs and ``grasping.evaluate`` judges it
(the same code as ``mushroom-harvest grasp-eval``): the perception scan (``scan_scene``, noise on),
a detector's ranked grasps on its fusion and detections, target selection (``select_target``),
and the chosen grasp executed in a fresh simulation of the true bed (``grasping.trial``: approach
checked for collisions, close at exactly f_safe, the root released, lift 5 cm, hold 0.2 s). A trial
succeeds when the gripper closes, holds and lifts the *target* cap without the measured squeeze
exceeding f_safe (10% solver tolerance).

- singles: beds of one mushroom (``generate_bed(1, seed)``, seeds from ``--first-seed``); the
  target is whatever ``select_target`` picks (no grasp selected = a failure);
- clusters: beds of 6-10 mushrooms; every mushroom whose cap comes within 2 mm of another's
  (``perception.metrics.in_clusters``) is a target in turn: ``select_target`` restricted to the
  detection matched to it (none = a failure).

The held-out seeds start at 50_000 (the training data draws its bed seeds from
``SeedSequence([seed, k])``). Detectors: ``analytic``; ``vgn`` (the shipped checkpoint, its
post-processing ``VgnSettings()``: threshold 0.5, the mask 4 voxels into surfaces), and two
ablations of it: ``vgn_threshold_0.9`` (VGN's threshold) and ``vgn_free_space_mask`` (VGN's mask,
which keeps 6% of the data's successful TCPs: they lie inside the cap); with ``--weights`` (VGN's
published ``vgn_conv.pth``, never copied into the project) ``vgn_published`` (VGN's conventions
and post-processing, ``vgn.VGN_CONVENTION``) and two ablations: ``vgn_published_naive`` (the key
map only, this project's conventions: the TCP not moved to the finger tips, the voxel centre;
post-processing as first looked at, threshold 0.9 and VGN's mask) and
``vgn_published_voxel_centre`` (VGN's TCP, but the grasp at the voxel centre). A checkpoint trained
on trials opened to the cap (``grasp-data --opening cap``) commands its predicted width plus 1 cm,
and ``vgn_full_opening`` is the same network commanding the full opening. Also measured: each
network's forward pass on one 40^3 grid (median of 20 after a warm-up, torch's threads) and the
whole ``detect`` call of each detector.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from mushroom_harvest.config import Config
from mushroom_harvest.grasping import make_detector
from mushroom_harvest.grasping.evaluate import REASONS, match, try_target, wilson
from mushroom_harvest.grasping.trial import OUTCOMES, GraspTrialSim
from mushroom_harvest.grasping.vgn import (
    PROJECT_CONVENTION,
    SHIPPED_CHECKPOINT,
    VGN_CONVENTION,
    VgnDetector,
    VgnSettings,
    predict,
)
from mushroom_harvest.perception.metrics import in_clusters
from mushroom_harvest.perception.perceive import scan_scene
from mushroom_harvest.scene import generate_bed


def forward_ms(net: torch.nn.Module, grids: list[np.ndarray], n: int = 20) -> dict[str, float]:
    """Median and fastest forward pass (ms) over ``n`` grids, after one warm-up."""
    predict(net, grids[0])
    times = []
    for k in range(n):
        t = time.perf_counter()
        predict(net, grids[k % len(grids)])
        times.append(time.perf_counter() - t)
    return {"median": round(1e3 * float(np.median(times)), 2), "min": round(1e3 * float(np.min(times)), 2),
            "n": n, "threads": torch.get_num_threads()}


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--singles", type=int, default=40)
    ap.add_argument("--cluster-beds", type=int, default=15)
    ap.add_argument("--first-seed", type=int, default=50_000)
    ap.add_argument("--checkpoint", default=None, help="this project's VGN checkpoint (default: the shipped one)")
    ap.add_argument("--weights", default=None, help="VGN's published weights (ethz-asl/vgn vgn_conv.pth)")
    ap.add_argument("--alt-threshold", type=float, default=0.9,
                    help="the shipped network also at this threshold (VGN's own 0.9)")
    ap.add_argument("--out", default="benchmarks/results/grasp.json")
    args = ap.parse_args()
    cfg = Config()
    shipped = make_detector("vgn", args.checkpoint, cfg)
    assert isinstance(shipped, VgnDetector)
    own = shipped.settings   # the checkpoint's post-processing (VgnSettings(), opening by its data)
    detectors: dict[str, object] = {"analytic": make_detector("analytic", cfg=cfg), "vgn": shipped,
                                    f"vgn_threshold_{args.alt_threshold:g}":
                                        replace(shipped, settings=replace(own, threshold=args.alt_threshold)),
                                    "vgn_free_space_mask": replace(shipped, settings=replace(own, inside_vox=0))}
    if own.opening != "full":   # trained on trials at the cap's opening: also commanded fully open
        detectors["vgn_full_opening"] = replace(shipped, settings=replace(own, opening="full"))
    published = None
    if args.weights:
        published = make_detector("vgn", cfg=cfg, weights=args.weights)
        assert isinstance(published, VgnDetector) and published.convention == VGN_CONVENTION
        detectors["vgn_published"] = published
        detectors["vgn_published_naive"] = replace(published, convention=PROJECT_CONVENTION,   # as first looked at
                                                   settings=VgnSettings(threshold=0.9, inside_vox=0))
        detectors["vgn_published_voxel_centre"] = replace(published, convention=replace(VGN_CONVENTION,
                                                                                        voxel_anchor=0.5))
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
    for n_bed, (group, scene, s) in enumerate(beds):
        res = scan_scene(scene, seed=s)
        grids.append(res.fusion.vgn.grid)
        matched = match(scene, res.detections)
        if group == "single":
            targets: list[int | None] = [None]
        else:
            targets = [m.id for m, c in zip(scene.mushrooms, in_clusters(scene.mushrooms), strict=True) if c]
        with GraspTrialSim(scene, cfg, local=False) as trials:   # the judge simulates the whole bed
            for name, det in detectors.items():
                t = time.perf_counter()
                grasps = det.detect(res.fusion, res.detections)  # type: ignore[attr-defined]
                detect_s[name].append(time.perf_counter() - t)
                for gt_id in targets:
                    r = try_target(trials, scene, res.detections, grasps, gt_id, matched)
                    row: dict[str, object] = {"group": group, "seed": s, "detector": name,
                                              "target_id": r.target_id, "mushrooms": len(scene.mushrooms),
                                              "grasps": len(grasps), "outcome": r.reason, "success": r.success}
                    if r.selection is not None and r.trial is not None:
                        sel, want = r.selection, scene.by_id(r.target_id if r.target_id is not None else
                                                             scene.mushrooms[0].id)
                        row.update(quality=round(sel.grasp.quality, 4), distance_mm=round(sel.distance_m * 1e3, 3),
                                   width_m=round(sel.grasp.width, 4), peak_force_N=round(r.trial.peak_force_N, 4),
                                   offset_mm=round(float(np.linalg.norm((sel.grasp.position - want.apex)[:2])) * 1e3,
                                                   3),
                                   tcp_below_apex_mm=round(float(want.apex[2] - sel.grasp.position[2]) * 1e3, 3))
                    rows.append(row)
        print(f"[{n_bed + 1}/{len(beds)}] {group} seed {s}: " +
              ", ".join(f"{r['detector']} {r['outcome']}" for r in rows if r["seed"] == s),
              file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0

    fwd = {"vgn": forward_ms(shipped.net, grids)}
    if published is not None:
        fwd["vgn_published"] = forward_ms(published.net, grids)
    summary: dict[str, object] = {}
    for name in detectors:
        for group in ("single", "cluster"):
            r = [x for x in rows if x["detector"] == name and x["group"] == group]
            k = sum(bool(x["success"]) for x in r)
            counts = {o: sum(x["outcome"] == o for x in r) for o in (*OUTCOMES, *REASONS)}
            summary[f"{name}_{group}"] = {"trials": len(r), "successes": k,
                                          "success_rate": round(k / len(r), 4) if r else None,
                                          "wilson95": wilson(k, len(r)),
                                          "outcomes": {o: c for o, c in counts.items() if c}}
    result = {
        "benchmark": "grasp", "summary": summary,
        "targets": {"single": 0.95, "cluster": 0.90},
        "vgn_forward_ms": fwd,
        "detect_ms": {k: {"median": round(1e3 * float(np.median(v)), 2), "max": round(1e3 * float(np.max(v)), 2)}
                      for k, v in detect_s.items()},
        "checkpoint": str(args.checkpoint or SHIPPED_CHECKPOINT.name),
        "checkpoint_train": {k: v for k, v in shipped.record.items() if k != "history"},
        "weights": None if published is None else {"file": Path(args.weights).name, **published.record,
                                                   "convention": published.convention.__dict__,
                                                   "tcp_shift_m": round(published.convention.tcp_shift_m(cfg), 6)},
        "vgn_settings": {k: d.settings.__dict__ for k, d in detectors.items() if isinstance(d, VgnDetector)},
        "beds": {"single": args.singles, "cluster": args.cluster_beds, "first_seed": args.first_seed},
        "wall_s": round(wall, 1), "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "trials": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps({"summary": {k: {kk: v[kk] for kk in ("trials", "successes", "success_rate", "outcomes")}
                                  for k, v in summary.items()},
                      "vgn_forward_ms": fwd, "detect_ms": result["detect_ms"]}, indent=2))


if __name__ == "__main__":
    main()
