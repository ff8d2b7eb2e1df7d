"""Ablations of the AB test's case B (45 mm, cap friction 0.3): what makes the bend (JSON out).

    .venv/bin/python benchmarks/ablations.py [--engines pybullet mujoco] [--seeds 0 1 2]
        [--out benchmarks/results/ablations.json]

Each variant changes one thing against the full planner (60 x 20, the paper's costs):

- ``full``: the planner as shipped;
- ``K=1``: the zero-noise sample only (the mean is never improved: no search);
- ``w_stress=0``: no stress reward (eq. 7 off), the distance and force terms alone;
- ``uniform``: infinite temperature, every sample weighted equally (the search without selection);
- ``scripted_pull``: no planner, a straight vertical pull at 5 cm/s with the grip at f_safe.

If the bend comes from MPPI's search, only ``full`` bends the root out within f_safe: K=1 and
uniform weights cannot find it, w_stress=0 has no reason to load the root, and the scripted pull
at f_safe slips off a cap of friction 0.3 (the AB window).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mushroom_harvest.config import Config
from mushroom_harvest.mushroom.model import classify_motion
from mushroom_harvest.planning.planner import make_master, plan_uprooting
from mushroom_harvest.scene import single_mushroom_scene
from mushroom_harvest.task import Q

VARIANTS: dict[str, dict[str, dict[str, float]]] = {
    "full": {},
    "K=1": {"mppi": {"samples": 1, "samples_after_detach": 1}},
    "w_stress=0": {"cost": {"w_stress": 0.0}},
    "uniform": {"mppi": {"initial_beta": 1e12, "ess_min_fraction": 0.99, "ess_max_fraction": 1.0}},
}


def scripted_pull(engine: str, cfg: Config) -> dict[str, object]:
    """A straight pull at 5 cm/s for the plan's 1.4 s, squeezing at f_safe, in the planner's master."""
    u = make_master(engine, single_mushroom_scene(), 0, cfg, 1)
    try:
        u.close_on_cap()
        action = np.r_[0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0]   # grip = 1.0 f_safe
        steps = round(cfg.mppi.time_limit_s / cfg.sim.control_dt_s)
        q = np.array([u.apply(action) for _ in range(steps)])
        fail = u.failure
        return {"detached": fail is not None,
                "motion": None if fail is None else classify_motion(fail.axial_Pa, fail.bending_Pa, fail.torsion_Pa),
                "tilt_at_detach_deg": None if fail is None else fail.tilt_deg,
                "peak_grip_force_N": float(q[:, Q["grip_N"]].max()),
                "cap_rise_mm": float((q[-1, Q["apex_z"]] - u.bed_apex_z) * 1e3)}
    finally:
        u.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--engines", nargs="+", default=["pybullet", "mujoco"], choices=["pybullet", "mujoco"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/ablations.json")
    args = ap.parse_args()
    base = Config().replace(mushroom={"cap_lateral_friction": 0.3})
    rows = []
    for engine in args.engines:
        for name, changes in VARIANTS.items():
            cfg = base.replace(**changes) if changes else base
            for seed in args.seeds if name != "K=1" else args.seeds[:1]:   # K=1 has no noise: one seed is all
                r = plan_uprooting(single_mushroom_scene(), 0, cfg, seed=seed, workers=args.workers, engine=engine)
                row = {"engine": engine, "variant": name, "seed": seed, "detached": r.detached,
                       "detach_time_s": r.detach_time_s, "motion": r.motion,
                       "tilt_at_detach_deg": r.tilt_at_detach_deg, "peak_grip_force_N": r.peak_grip_force_N,
                       "reached_goal": r.reached_goal, "stress_at_detach": r.stress_at_detach,
                       "planning_wall_s": r.planning_wall_s}
                rows.append(row)
                print(f"{engine:8s} {name:12s} seed {seed}: {r.motion or 'not detached'} at "
                      f"{r.detach_time_s or 0:.3f} s, tilt "
                      f"{r.tilt_at_detach_deg or 0:.1f} deg, peak grip {r.peak_grip_force_N:.2f} N, "
                      f"goal {r.reached_goal}", flush=True)
        row = {"engine": engine, "variant": "scripted_pull", "seed": None, **scripted_pull(engine, base)}
        rows.append(row)
        print(f"{engine:8s} scripted_pull: {row['motion'] or 'not detached'}, peak grip "
              f"{row['peak_grip_force_N']:.2f} N, cap rise {row['cap_rise_mm']:.1f} mm", flush=True)
    out = {"case": "B (mu 0.3), 45 mm cap, 60 x 20", "variants": [*VARIANTS, "scripted_pull"], "runs": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2, default=float))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
