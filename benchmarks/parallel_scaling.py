"""How well this machine runs two rollout workers at once (JSON out).

    .venv/bin/python benchmarks/parallel_scaling.py [--steps 6000] [--repeats 3]
        [--out benchmarks/results/parallel_scaling.json]

Is the planner's 2-worker speed-up (``benchmarks/planner.py``) bounded by the machine? This runs
the rollouts' own inner loop (``UprootSim.apply``, one control step of the default mushroom held
by the gripper, at the rollouts' physics step) in one process alone, then in two processes at the
same time (both set up first, then released together by a barrier), and a pure-Python arithmetic
loop the same way as a reference that touches no engine; each ``--repeats`` times.
``efficiency`` = a process's throughput beside another / alone (medians); the best 2-process
speed-up the machine allows is ``2 x efficiency``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np


def _rollout_loop(steps: int, barrier: Any) -> float:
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
        barrier.wait()
        t0 = time.perf_counter()
        for i in range(steps):
            if i % 20 == 0:          # as a rollout: back to the start every horizon
                usim.restore(start)
            usim.apply(action)
        rate = steps / (time.perf_counter() - t0)
    usim.sim.close()
    return rate


def _python_loop(steps: int, barrier: Any) -> float:
    """Iterations per second of a fixed pure-Python loop (no engine, no NumPy)."""
    barrier.wait()
    t0 = time.perf_counter()
    acc = 0.0
    for i in range(steps * 2000):
        acc += (i % 7) * 0.5
    return steps / (time.perf_counter() - t0)


def _child(name: str, steps: int, barrier: Any, queue: Any) -> None:
    queue.put({"rollout": _rollout_loop, "python": _python_loop}[name](steps, barrier))


def _run(name: str, steps: int, n: int) -> list[float]:
    """Throughput of each of ``n`` processes started together."""
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_child, args=(name, steps, barrier, queue)) for _ in range(n)]
    for p in procs:
        p.start()
    rates = [queue.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
    return rates


def _measure(name: str, steps: int, repeats: int) -> dict[str, object]:
    alone = [_run(name, steps, 1)[0] for _ in range(repeats)]
    pair = [float(np.mean(_run(name, steps, 2))) for _ in range(repeats)]
    eff = float(np.median(pair) / np.median(alone))
    return {"alone_per_s": alone, "beside_another_per_s": pair, "efficiency": eff,
            "efficiency_range": [min(pair) / max(alone), max(pair) / min(alone)],
            "best_two_process_speedup": 2.0 * eff}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=6000, help="control steps per process and run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/results/parallel_scaling.json")
    args = ap.parse_args()
    if args.steps < 100 or args.repeats < 1:
        ap.error("--steps must be at least 100 and --repeats at least 1")
    result = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "steps": args.steps,
              "repeats": args.repeats, "rollout_control_step": _measure("rollout", args.steps, args.repeats),
              "pure_python": _measure("python", args.steps, args.repeats)}
    for k in ("rollout_control_step", "pure_python"):
        r = result[k]
        lo, hi = r["efficiency_range"]
        print(f"{k}: alone {np.median(r['alone_per_s']):.0f}/s, beside another "
              f"{np.median(r['beside_another_per_s']):.0f}/s, efficiency {r['efficiency']:.2f} "
              f"(range {lo:.2f}-{hi:.2f}; "
              f"best 2-process speed-up {r['best_two_process_speedup']:.2f}x)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
