"""Arm motion per harvested mushroom, one idea at a time (issue 17's "measure each").

Runs the harvesting loop on the same beds (the shipped demo bed and generated clustered beds, the
same seeds) under cumulative settings, from the earlier cycle's parameters to today's defaults:

    earlier    park before every scan, descent/lift at 0.05 m/s and 0.5 m/s^2, free-space moves at
               0.5 / 0.3 / 0.3 of the velocity / acceleration / jerk limits, 0.6 s drop wait
    + cartesian  descent and lift at 0.25 m/s, 3 m/s^2
    + no park    scan from the drop-off (park only where the arm would hide the bed)
    + drop       0.3 s drop wait
    + limits     free-space moves at 0.8 / 0.5 / 0.5 of the limits
    + cartesian 0.4  descent and lift at 0.4 m/s, 5 m/s^2
    + limits 0.9     free-space moves at 0.9 / 0.7 / 0.7 of the limits

Each row says whether its settings are the defaults (``is_defaults``).

The timing is today's (Ruckig, jerk-limited) in every row; with the trapezoidal timing it replaced
and the earlier parameters the harvest benchmark measured 8.2 s (singles) and 9.0 s (clusters) of arm
motion per harvested mushroom (``benchmarks/results/harvest_envelope_open.json`` at commit 58bf94d).
Arm motion is simulated time, so the machine's load does not change it. Writes ``--out`` (JSON).

    .venv/bin/python benchmarks/cycle.py [--beds 2] [--seed 0] [--out benchmarks/results/cycle.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from mushroom_harvest.config import Config
from mushroom_harvest.evaluate import demo_scene, run_harvest
from mushroom_harvest.scene import generate_bed

STEPS: tuple[tuple[str, dict[str, object]], ...] = (
    ("earlier", {"scan_from": "park", "cartesian_speed_m_s": 0.05, "cartesian_accel_m_s2": 0.5,
                 "speed_fraction": 0.5, "accel_fraction": 0.3, "jerk_fraction": 0.3, "drop_wait_s": 0.6}),
    ("+ cartesian", {"cartesian_speed_m_s": 0.25, "cartesian_accel_m_s2": 3.0}),
    ("+ no park", {"scan_from": "drop-off"}),
    ("+ drop", {"drop_wait_s": 0.3}),
    ("+ limits", {"speed_fraction": 0.8, "accel_fraction": 0.5, "jerk_fraction": 0.5}),
    ("+ cartesian 0.4", {"cartesian_speed_m_s": 0.4, "cartesian_accel_m_s2": 5.0}),
    ("+ limits 0.9", {"speed_fraction": 0.9, "accel_fraction": 0.7, "jerk_fraction": 0.7}),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--beds", type=int, default=2, help="generated clustered beds besides the demo bed")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", default=None, help="comma-separated step numbers to run (default: all; the settings "
                                                  "of the steps before are applied either way)")
    ap.add_argument("--out", default="benchmarks/results/cycle.json")
    args = ap.parse_args()
    beds = [("demo", demo_scene())] + [(f"cluster_{k}", generate_bed(5, 100 + k)) for k in range(args.beds)]
    defaults = Config().harvest
    harvest: dict[str, object] = {}
    rows = []
    t0 = time.perf_counter()
    wanted = None if args.steps is None else {int(k) for k in args.steps.split(",")}
    for index, (name, change) in enumerate(STEPS):
        harvest.update(change)
        cfg = Config().replace(harvest=dict(harvest))
        if wanted is not None and index not in wanted:
            continue
        picks = harvested = 0
        arm_s = 0.0
        split: dict[str, float] = {}
        for bed_name, scene in beds:
            folder = Path("runs") / "benchmark_cycle" / name.replace(" ", "").replace("+", "plus_") / bed_name
            s = run_harvest(scene, cfg, folder, args.seed, False, None, label=f"{name}: {bed_name}")
            picks += s["picks"]
            harvested += s["harvested"]
            for p in s["pick_log"]:
                arm_s += p["robot_s"]
                for seg, v in p["segments_s"].items():
                    split[seg] = split.get(seg, 0.0) + v
        row = {"step": name, "harvest": dict(harvest), "is_defaults": cfg.harvest == defaults,
               "mushrooms": sum(len(sc.mushrooms) for _, sc in beds),
               "harvested": harvested, "picks": picks,
               "arm_motion_per_harvested_s": round(arm_s / max(harvested, 1), 3),
               "arm_motion_per_pick_s": round(arm_s / max(picks, 1), 3),
               "split_per_harvested_s": {k: round(v / max(harvested, 1), 3) for k, v in split.items()}}
        rows.append(row)
        print(f"{name:12s} {harvested}/{row['mushrooms']} in {picks} picks: {row['arm_motion_per_harvested_s']:.2f} s "
              f"of arm motion per harvested mushroom", flush=True)
    out = {"benchmark": "cycle", "beds": [b for b, _ in beds], "seed": args.seed, "steps": rows,
           "wall_s": round(time.perf_counter() - t0, 1)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
