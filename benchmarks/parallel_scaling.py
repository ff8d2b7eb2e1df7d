"""How well this machine runs two rollout workers at once (JSON out).

    .venv/bin/python benchmarks/parallel_scaling.py [--steps 3000] [--out benchmarks/results/parallel_scaling.json]

The planner's 2-worker speed-up (``benchmarks/planner.py``) is bounded by the machine before the
code: this runs the rollouts' own inner loop (``UprootSim.apply``, one control step of the default
mushroom held by the gripper, at the rollouts' physics step) in one process alone, then in two
processes at the same time, and a pure-Python arithmetic loop the same way as a reference that
touches no engine. ``efficiency`` = a process's throughput beside another / alone; the best
2-process speed-up the machine allows is ``2 x efficiency``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import time
from pathlib import Path

import numpy as np


def _rollout_loop(steps: int) -> float:
    """Control steps per second of ``UprootSim.apply`` (the rollout workers' inner loop)."""
    from mushroom_harvest.config import Config
    from mushroom_harvest.planning.uproot import UprootSim
    from mushroom_harvest.scene import single_mushroom_scene

    cfg = Config()
    scene = single_mushroom_scene()
    usim = UprootSim(scene, scene.mushrooms[0].id, cfg)
    usim.close_on_cap(2.0)
    action = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0 / cfg.gripper.f_safe_N])
    with usim.sim.time_step(cfg.mppi.rollout_physics_dt_s or cfg.sim.physics_dt_s):
        start = usim.save()
        t0 = time.perf_counter()
        for i in range(steps):
            if i % 20 == 0:          # as a rollout: back to the start every horizon
                usim.restore(start)
            usim.apply(action)
        rate = steps / (time.perf_counter() - t0)
    usim.sim.close()
    return rate


def _python_loop(steps: int) -> float:
    """Iterations per second of a fixed pure-Python loop (no engine, no NumPy)."""
    t0 = time.perf_counter()
    acc = 0.0
    for i in range(steps * 2000):
        acc += (i % 7) * 0.5
    return steps / (time.perf_counter() - t0)


def _measure(fn, steps: int) -> dict[str, float]:  # type: ignore[no-untyped-def]
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        alone = pool.apply(fn, (steps,))
    with ctx.Pool(2) as pool:
        pair = pool.map(fn, [steps, steps])
    eff = float(np.mean(pair)) / alone
    return {"alone_per_s": alone, "beside_another_per_s": float(np.mean(pair)), "efficiency": eff,
            "best_two_process_speedup": 2.0 * eff}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000, help="control steps per process")
    ap.add_argument("--out", default="benchmarks/results/parallel_scaling.json")
    args = ap.parse_args()
    if args.steps < 100:
        ap.error("--steps must be at least 100")
    result = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "steps": args.steps,
              "rollout_control_step": _measure(_rollout_loop, args.steps),
              "pure_python": _measure(_python_loop, args.steps)}
    for k in ("rollout_control_step", "pure_python"):
        r = result[k]
        print(f"{k}: alone {r['alone_per_s']:.0f}/s, beside another {r['beside_another_per_s']:.0f}/s, "
              f"efficiency {r['efficiency']:.2f} (best 2-process speed-up {r['best_two_process_speedup']:.2f}x)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
