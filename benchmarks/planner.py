"""Planning wall time and real-time factor of the MPPI uprooting planner (JSON out).

    .venv/bin/python benchmarks/planner.py [--workers 1 2] [--rollout-dt 0.001 0.002] [--samples 60]
        [--out benchmarks/results/planner.json]

Case B of the AB test (cap friction 0.3) at the paper's settings (60 samples, horizon 20) over
the full 1.4 s (140 control steps, carrying on after detachment), once per worker count, with
where the time goes: stepping (the busiest worker's simulation), state synchronisation (workers
replaying the master's steps), cost evaluation, planner arithmetic, and inter-process traffic.
The paper: 70 s for 1.4 s on a 14-core i5-13600K. The baseline for ratios is the 1-worker run
of the same invocation: the first worker count at the master's physics step (1 ms rollouts, the
exact model), so the coarser rollouts' gain and the workers' gain are both ratios measured in one
run on this shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

from mushroom_harvest.config import Config
from mushroom_harvest.planning.planner import plan_uprooting
from mushroom_harvest.scene import single_mushroom_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--rollout-dt", type=float, nargs="+", default=[0.001, 0.002],
                    help="rollout physics steps to compare (s); the master always steps at sim.physics_dt_s")
    ap.add_argument("--samples", type=int, default=60)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results/planner.json")
    args = ap.parse_args()
    runs = []
    for dt in args.rollout_dt:
        cfg = Config().replace(mushroom={"cap_lateral_friction": 0.3},
                               mppi={"samples": args.samples, "horizon": args.horizon, "rollout_physics_dt_s": dt})
        for w in args.workers:
            r = plan_uprooting(single_mushroom_scene(), 0, cfg, seed=args.seed, workers=w, run_full=True)
            row = {"workers": w, "rollout_physics_dt_s": dt, "planning_wall_s": r.planning_wall_s,
                   "sim_time_s": r.sim_time_s, "real_time_factor": r.sim_time_s / r.planning_wall_s,
                   "timing_s": r.timing, "motion": r.motion, "detached": r.detached,
                   "stress_at_detach": r.stress_at_detach, "tilt_at_detach_deg": r.tilt_at_detach_deg}
            runs.append(row)
            print(f"rollouts at {dt * 1e3:g} ms, workers {w}: {r.planning_wall_s:.1f} s for {r.sim_time_s:.2f} s "
                  f"simulated (real-time factor {row['real_time_factor']:.3f}), {r.motion}; split " +
                  ", ".join(f"{k} {v:.1f}" for k, v in r.timing.items()), flush=True)
    base = runs[0]["planning_wall_s"]
    for row in runs:
        row["speedup_vs_first"] = base / row["planning_wall_s"]
    result = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
              "settings": {"samples": args.samples, "horizon": args.horizon, "steps": 140, "case": "B (mu 0.3)",
                           "master_physics_dt_s": Config().sim.physics_dt_s},
              "paper_reference_s": 70.0, "goal_s": 35.0, "runs": runs}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
