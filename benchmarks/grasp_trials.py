"""Grasp-data trials per second: the whole bed in every trial against only the mushrooms near the
grasp (``GraspTrialSim(local=...)``, JSON out), and how often the two give the same outcome.

    .venv/bin/python benchmarks/grasp_trials.py [--scenes 6] [--points 32] [--first-scene 90000]
        [--local-dt 0.002] [--near-m 0.03] [--out benchmarks/results/grasp_trials.json]

The ablations behind the defaults (``benchmarks/results/grasp_trials_*.json``): ``--local-dt
0.001`` (locality alone), ``--local-dt 0.001 --near-m 0.015`` (a shorter reach), ``--local-dt
0.005`` (a coarser step).

Scenes are made as ``grasp-data`` makes them (``data.label_scene``, seed 0, scene numbers from
``--first-scene`` so that they are not the shipped data's), labelled twice in this one process,
whole bed first, then local, so both see the same machine. Reported: the trial phase's wall time
and trials per second of each, the ratio, and the share of the trials whose outcome
(``trial.OUTCOMES``) and of the points whose label agree. Trials are deterministic, so a
disagreement is the physics of the far mushrooms changing a contact's numbers (solver islands),
not noise between runs.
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

from mushroom_harvest.config import Config
from mushroom_harvest.grasping import trial
from mushroom_harvest.grasping.data import DataRecipe, label_scene
from mushroom_harvest.grasping.trial import OUTCOMES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--points", type=int, default=32)
    ap.add_argument("--first-scene", type=int, default=90_000)
    ap.add_argument("--local-dt", type=float, default=0.002, help="the local trials' physics step (s)")
    ap.add_argument("--near-m", type=float, default=trial.NEAR_M,
                    help="ablation: the local trials' reach (m; trial.NEAR_M, set for this run only)")
    ap.add_argument("--out", default="benchmarks/results/grasp_trials.json")
    args = ap.parse_args()
    cfg = Config()
    trial.NEAR_M = args.near_m   # read by GraspTrialSim._approach at every trial
    base = DataRecipe(points=args.points)
    rows = []
    totals = {"whole": 0.0, "local": 0.0}
    agree = trials = label_agree = points = 0
    confusion: dict[str, int] = {}
    for k in range(args.first_scene, args.first_scene + args.scenes):
        res = {}
        for mode, local in (("whole", False), ("local", True)):
            recipe = replace(base, local_trials=local, trial_dt_s=args.local_dt if local else cfg.sim.physics_dt_s)
            arrays, stats = label_scene(k, recipe, 0, cfg)
            res[mode] = (arrays, stats)
            totals[mode] += stats["trials_s"]
        a, b = res["whole"][0], res["local"][0]
        same = a["trial_outcome"] == b["trial_outcome"]
        agree += int(same.sum())
        trials += same.size
        label_agree += int((a["label"] == b["label"]).sum())
        points += a["label"].size
        for x, y in zip(a["trial_outcome"][~same], b["trial_outcome"][~same], strict=True):
            key = f"{OUTCOMES[x]}->{OUTCOMES[y]}"
            confusion[key] = confusion.get(key, 0) + 1
        row = {"scene": k, "mushrooms": res["whole"][1]["mushrooms"], "trials": int(same.size),
               "whole_s": round(res["whole"][1]["trials_s"], 3), "local_s": round(res["local"][1]["trials_s"], 3),
               "outcomes_agree": int(same.sum())}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    result = {
        "benchmark": "grasp_trials", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "host": platform.node(),
        "cpus": os.cpu_count(), "scenes": args.scenes, "points": args.points, "yaws": base.yaws,
        "local_dt_s": args.local_dt, "whole_dt_s": cfg.sim.physics_dt_s,
        "near_m": args.near_m, "touch_m": trial.TOUCH_M,
        "trials": trials,
        "whole_bed": {"trials_s": round(totals["whole"], 2), "trials_per_s": round(trials / totals["whole"], 2)},
        "local": {"trials_s": round(totals["local"], 2), "trials_per_s": round(trials / totals["local"], 2)},
        "speedup": round(totals["whole"] / totals["local"], 2),
        "outcome_agreement": round(agree / trials, 4), "label_agreement": round(label_agree / points, 4),
        "disagreements": confusion, "per_scene": rows,
        "command": "benchmarks/grasp_trials.py " + " ".join(sys.argv[1:]),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "per_scene"}, indent=2))


if __name__ == "__main__":
    main()
