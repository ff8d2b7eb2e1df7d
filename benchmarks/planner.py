"""Planning wall time and real-time factor of the MPPI uprooting planner, both engines side by side (JSON out).

    .venv/bin/python benchmarks/planner.py [--engines pybullet mujoco] [--workers 1 2] [--seeds 0 1 2]
        [--out benchmarks/results/planner.json]

Case B of the AB test (cap friction 0.3, the default 45 mm mushroom) at the paper's settings
(60 samples x horizon 20 until the root fails; then ``mppi.samples_after_detach`` x
``horizon_after_detach``, 30 x 10 by default; ``--paper-after-detach`` keeps 60 x 20 throughout),
in two modes:

- ``until_goal``: the plan as ``plan`` runs it, until the freed cap reaches the goal or 140
  control steps;
- ``full``: all 140 control steps (1.4 s simulated), carrying on after the goal.

Each run reports wall time, real-time factor (simulated / wall) and where the time went per
update: stepping (the engine's simulation: the busiest PyBullet worker, or MuJoCo's batched C
rollout), failure handling (MuJoCo: resuming samples whose root failed), state sync (PyBullet:
workers replaying the master; MuJoCo: building controls and reading quantities in NumPy), cost
evaluation, planner arithmetic and inter-process traffic. Ratios are against the first run of
the same invocation (PyBullet, 1 worker, the same seed), so they hold on a shared, noisy machine.
The goal: real time, 1.4 s simulated in at most 1.4 s wall on 2 cores (at least 5 s).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mushroom_harvest.config import Config
from mushroom_harvest.planning.planner import make_master, plan_uprooting
from mushroom_harvest.scene import single_mushroom_scene


def step_cost_us(engine: str, cfg: Config, samples: int = 12, horizon: int = 20, repeats: int = 3) -> dict[str, float]:
    """Wall time per physics step of the rollouts (one thread or process), the fingers on the cap
    and the hand still, so that the root does not fail: the engine's own cost with the contacts
    the plan pays for, and the Python around it."""
    u = make_master(engine, single_mushroom_scene(), 0, cfg, 1)
    try:
        u.close_on_cap()
        actions = np.zeros((samples, horizon, 7))
        actions[..., 6] = u.start_grip_N / cfg.gripper.f_safe_N
        u.rollouts(actions)
        best = min(_timed(u.rollouts, actions) for _ in range(repeats))
        dt = cfg.mujoco.rollout_physics_dt_s if engine == "mujoco" else cfg.mppi.rollout_physics_dt_s
        steps = samples * horizon * round(cfg.sim.control_dt_s / dt)
        return {"rollout_physics_dt_s": dt, "us_per_physics_step": best / steps * 1e6,
                "us_per_control_step": best / (samples * horizon) * 1e6}
    finally:
        u.close()


def _timed(fn: Callable[..., object], *args: object) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--engines", nargs="+", default=["pybullet", "mujoco"], choices=["pybullet", "mujoco"])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="PyBullet processes / MuJoCo threads")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--modes", nargs="+", default=["until_goal", "full"], choices=["until_goal", "full"])
    ap.add_argument("--paper-after-detach", action="store_true", help="60 x 20 after the root failed too")
    ap.add_argument("--after-detach", type=int, nargs=2, metavar=("K", "T"), default=None,
                    help="samples and horizon once the root has failed (default: the configuration's)")
    ap.add_argument("--out", default="benchmarks/results/planner.json")
    args = ap.parse_args()
    mppi = {"samples_after_detach": 0, "horizon_after_detach": 0} if args.paper_after_detach else {}
    if args.after_detach:
        mppi = {"samples_after_detach": args.after_detach[0], "horizon_after_detach": args.after_detach[1]}
    cfg = Config().replace(mushroom={"cap_lateral_friction": 0.3}, mppi=mppi)
    steps = {e: step_cost_us(e, cfg) for e in args.engines}
    for e, v in steps.items():
        print(f"{e}: {v['us_per_physics_step']:.1f} us per {v['rollout_physics_dt_s'] * 1e3:g} ms physics step, "
              f"{v['us_per_control_step']:.0f} us per control step (one thread)", flush=True)
    runs = []
    for engine in args.engines:
        for w in args.workers:
            for mode in args.modes:
                for seed in args.seeds:
                    r = plan_uprooting(single_mushroom_scene(), 0, cfg, seed=seed, workers=w, engine=engine,
                                       run_full=mode == "full")
                    per_update = {k: v / max(r.updates, 1) * 1e3 for k, v in r.timing.items()}
                    row = {"engine": engine, "workers": w, "mode": mode, "seed": seed,
                           "planning_wall_s": r.planning_wall_s, "sim_time_s": r.sim_time_s,
                           "real_time_factor": r.sim_time_s / r.planning_wall_s, "updates": r.updates,
                           "reached_goal": r.reached_goal, "timing_s": r.timing, "per_update_ms": per_update,
                           "motion": r.motion, "detach_time_s": r.detach_time_s,
                           "tilt_at_detach_deg": r.tilt_at_detach_deg,
                           "peak_grip_force_N": r.peak_grip_force_N}
                    runs.append(row)
                    print(f"{engine:8s} w={w} {mode:10s} seed {seed}: {r.planning_wall_s:6.2f} s for "
                          f"{r.sim_time_s:.2f} s simulated (RTF {row['real_time_factor']:.2f}), {r.motion}, "
                          f"goal {r.reached_goal}; per update (ms) "
                          + ", ".join(f"{k} {v:.1f}" for k, v in per_update.items()), flush=True)
    for row in runs:
        base = next(b for b in runs if b["mode"] == row["mode"] and b["seed"] == row["seed"])
        row["speedup_vs_first"] = base["planning_wall_s"] / row["planning_wall_s"]
    c = Config()
    result = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
              "settings": {"samples": c.mppi.samples, "horizon": c.mppi.horizon,
                           "after_detach": [cfg.mppi.samples_after_detach or cfg.mppi.samples,
                                            cfg.mppi.horizon_after_detach or cfg.mppi.horizon],
                           "steps": 140, "case": "B (mu 0.3)", "master_physics_dt_s": c.sim.physics_dt_s,
                           "rollout_physics_dt_s": {"pybullet": c.mppi.rollout_physics_dt_s,
                                                    "mujoco": c.mujoco.rollout_physics_dt_s}},
              "paper_reference_s": 70.0, "goal_s": 1.4, "must_reach_s": 5.0, "rollout_step_cost": steps,
              "runs": runs}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
