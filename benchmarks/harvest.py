"""Issue 7 acceptance: the whole harvesting loop on generated beds, true parameters perturbed.

Singles (one well-separated mushroom per bed) and clustered beds of 5-12 mushrooms, each bed
harvested until empty; success = harvested without bruising. Writes
benchmarks/results/harvest.json with both aggregates beside the anchors, and the run folders
(reports, per-bed summaries) under runs/benchmark_harvest/seedS/.

    .venv/bin/python benchmarks/harvest.py [--singles 20] [--clusters 4] [--samples 60] [--seed 0]
        [--engine pybullet|mujoco] [--out benchmarks/results/harvest.json]

``--engine`` picks the planner's engine; the real world is always PyBullet's Panda, and the beds
depend on the seed alone, so two runs with the same seed and another engine are the same beds.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from mushroom_harvest.config import Config
from mushroom_harvest.evaluate import evaluate_beds

ANCHORS = {
    "singles_target": 0.95, "clusters_target": 0.85, "bruise_rate_max": 0.02, "collateral_rate_max": 0.02,
    "penn_state_first_pass": 0.90, "penn_state_second_pass": 0.942, "houston_singles": 1.0,
    "houston_clusters": 0.64, "research_robot_s_per_mushroom": 6.5, "commercial_s_per_mushroom": 1.8,
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--singles", type=int, default=20, help="single-mushroom beds")
    ap.add_argument("--clusters", type=int, default=4, help="clustered beds of 5-12")
    ap.add_argument("--samples", type=int, default=None, help="MPPI samples (default: config, 60)")
    ap.add_argument("--horizon", type=int, default=None, help="MPPI horizon (default: config, 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--engine", choices=["pybullet", "mujoco"], default=None, help="planner engine (default: config)")
    ap.add_argument("--out", default="benchmarks/results/harvest.json")
    args = ap.parse_args()
    cfg = Config() if args.engine is None else Config().replace(mppi={"engine": args.engine})
    if args.samples or args.horizon:
        cfg = cfg.replace(mppi={k: v for k, v in (("samples", args.samples), ("horizon", args.horizon)) if v})
    # per-bed run folders and reports (not committed)
    runs = Path("runs") / "benchmark_harvest" / cfg.mppi.engine / f"seed{args.seed}"
    t0 = time.perf_counter()
    result = {"config": {"engine": cfg.mppi.engine, "samples": cfg.mppi.samples,
                         "horizon": cfg.mppi.horizon,
                         "after_detach": [cfg.mppi.samples_after_detach, cfg.mppi.horizon_after_detach],
                         "plan_yield_factor": cfg.harvest.plan_yield_factor, "detector": cfg.harvest.detector,
                         "spreads": {"stiffness": cfg.harvest.stiffness_spread, "yield": cfg.harvest.yield_spread,
                                     "friction": cfg.harvest.friction_spread}},
              "anchors": ANCHORS}
    if args.singles:
        agg = evaluate_beds(cfg, args.singles, args.seed, runs / "singles", singles=True)
        result["singles"] = agg
        print(f"singles: {agg['success_rate']:.1%} of {agg['mushrooms']}", flush=True)
    if args.clusters:
        agg = evaluate_beds(cfg, args.clusters, args.seed + 1, runs / "clusters")
        result["clusters"] = agg
        print(f"clusters: {agg['success_rate']:.1%} of {agg['mushrooms']}, bruised {agg['bruise_rate']:.1%}, "
              f"collateral {agg['collateral_rate']:.1%}", flush=True)
    result["wall_s"] = time.perf_counter() - t0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2, default=float))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
