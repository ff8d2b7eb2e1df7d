"""The MPPI planner's own cost per update, without any physics (JSON out).

    .venv/bin/python benchmarks/mppi_overhead.py [--updates 2000] [--out benchmarks/results/mppi_overhead.json]

At the paper's settings (K = 60, T = 20) and the twist + grip action space (U = 7), for both
samplers, against two engine-free environments whose rollout costs next to nothing:
- ``zero``: every cost 0 (all weights equal; the temperature search is skipped);
- ``random``: seeded random costs, so the temperature is re-solved whenever the ESS leaves its band
  (the planner's worst case); once more with the optional step (acceleration) limit on.
Reported per update, median and 95th percentile in microseconds: ``total`` (the whole update),
``planner`` (``total`` minus ``rollout``, the time inside ``env.rollout``), split into ``sample`` (drawing the
noise) and ``arithmetic`` (shift, scale, clip, discount, weights, temperature, mean). Also the
one-off construction time (Halton points and the spline basis). Compare ``planner`` with the
rollout time of a real environment (~0.4-0.75 s per update in PyBullet, benchmarks/results/planner.json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from mushroom_harvest.config import Config
from mushroom_harvest.planning import MPPI, MppiSettings
from mushroom_harvest.task import twist_grip_bounds


class CheapEnv:
    """Twist + grip bounds; costs either zero or seeded random (no simulation at all)."""

    def __init__(self, kind: str, seed: int = 0) -> None:
        self.kind = kind
        self.action_dim = 7
        self.action_low, self.action_high = twist_grip_bounds(Config().mppi, 0.0, 1.0)
        self._rng = np.random.default_rng(seed)

    def rollout(self, actions: np.ndarray) -> np.ndarray:
        K, T, _ = actions.shape
        if self.kind == "zero":
            return np.zeros((K, T))
        return self._rng.uniform(0.0, 1.0, (K, T)) * self._rng.lognormal(0.0, 1.0)


def _pct(values: list[float]) -> dict[str, float]:
    us = np.asarray(values) * 1e6
    return {"median_us": float(np.median(us)), "p95_us": float(np.percentile(us, 95))}


def measure(sampling: str, env_kind: str, updates: int, step_limit: bool = False) -> dict[str, object]:
    # the step limit as an acceleration bound would set it: 1 m/s^2 and 10 rad/s^2 over 10 ms
    max_step = (0.01,) * 3 + (0.1,) * 3 + (float("inf"),) if step_limit else None
    settings = MppiSettings.from_config(Config().mppi, sampling=sampling, max_step=max_step)
    t = time.perf_counter()
    mppi = MPPI(settings, seed=0)
    construct_s = time.perf_counter() - t
    env = CheapEnv(env_kind)
    for _ in range(50):  # warm-up
        mppi.update(env)
    rows = [mppi.update(env).stats for _ in range(updates)]
    return {
        "sampling": sampling, "env": env_kind, "step_limit": step_limit, "updates": updates,
        "construct_ms": construct_s * 1e3,
        "total": _pct([s.total_s for s in rows]),
        "planner": _pct([s.total_s - s.env_s for s in rows]),
        "sample": _pct([s.sample_s for s in rows]),
        "arithmetic": _pct([s.arithmetic_s for s in rows]),
        "rollout": _pct([s.env_s for s in rows]),
        "mean_ess": float(np.mean([s.ess for s in rows])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--out", default="benchmarks/results/mppi_overhead.json")
    args = parser.parse_args()
    cfg = Config().mppi
    results = [measure(sampling, kind, args.updates) for sampling in ("halton-spline", "gaussian")
               for kind in ("zero", "random")]
    results.append(measure("halton-spline", "random", args.updates, step_limit=True))
    report = {
        "benchmark": "mppi_overhead",
        "samples": cfg.samples, "horizon": cfg.horizon, "action_dim": 7,
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count(), "numpy": np.__version__},
        "results": results,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    for r in results:
        limit = " +step limit" if r["step_limit"] else ""
        print(f"{r['sampling']:>13} {r['env']:>6}{limit}: planner {r['planner']['median_us']:7.1f} us median "
              f"({r['planner']['p95_us']:.1f} p95), sample {r['sample']['median_us']:.1f}, "
              f"arithmetic {r['arithmetic']['median_us']:.1f}, construct {r['construct_ms']:.1f} ms")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
