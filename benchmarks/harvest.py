"""The whole harvesting loop on generated beds, true parameters perturbed (issues 7, 19 and 20).

Singles (one well-separated mushroom per bed) and clustered beds of 5-12 mushrooms, each bed
harvested until empty; success = harvested without bruising (a bruise: the fingers' total normal
force on a cap above f_safe at any physics step). Writes the aggregates beside the anchors into
``--out``, and the run folders (reports, per-bed summaries) under runs/benchmark_harvest/.

    .venv/bin/python benchmarks/harvest.py [--singles 20] [--clusters 4] [--samples 60] [--seed 0]
        [--engine pybullet|mujoco] [--world-spread 1.0] [--outside 0] [--uproot open-loop|closed-loop]
        [--rough 0] [--pins 8] [--set SECTION.KEY=VALUE ...] [--out benchmarks/results/harvest.json]

``--engine`` picks the planner's engine; the real world is always PyBullet's Panda, and the beds
depend on the seed alone, so two runs with the same seed and another engine are the same beds.
``--world-spread F``: the real world draws its true E, S_y and cap friction from F times the spread
the planner assumes (``harvest.world_*_spread``; F = 2: E and S_y +-40 %, friction +-0.1), so truths
fall outside what the planner plans for. ``--outside N``: also N runs (seeds) of ``OUTSIDE_BED``, a
bed of four whose true values the bed file fixes outside the assumed spread. Every pick's
``trajectory.json`` is checked against the Panda's four limits (``trajectories`` in the result);
``cycle_per_mushroom_s`` splits the time per harvested mushroom (arm motion by segment).
``--rough N``: also N rough beds (furrows, clumps, partly sunk caps; ``docs/beds.md``) of 4-8
harvest-size caps and ``--pins`` pins and small buttons, bed seeds ``(seed + 2) * 1000 + b``, harvested
selectively: ``rough`` in the result counts the ready caps harvested, the small ones left standing,
disturbed and torn out, and the bruised (issue 19's acceptance: >= 90 %, >= 98 %, 0).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from mushroom_harvest.config import Config, with_settings
from mushroom_harvest.evaluate import aggregate, evaluate_beds, run_harvest
from mushroom_harvest.scene import Scene, generate_bed

#: The bed of four beyond the envelope (issue 20's report): per mushroom, the true value that the bed
#: file fixes, as a factor of the identified one (E, S_y) or as the friction itself.
OUTSIDE = ({"yield_stress_Pa": 1.56}, {"young_modulus_Pa": 0.55}, {"young_modulus_Pa": 1.7},
           {"cap_lateral_friction": 0.2})
OUTSIDE_SEED = 42

ANCHORS = {
    "singles_target": 0.95, "clusters_target": 0.85, "bruise_rate_max": 0.02, "collateral_rate_max": 0.02,
    "penn_state_first_pass": 0.90, "penn_state_second_pass": 0.942, "houston_singles": 1.0,
    "houston_clusters": 0.64, "research_robot_s_per_mushroom": 6.5, "commercial_s_per_mushroom": 1.8,
}


def outside_bed(cfg: Config) -> Scene:
    """Four well-separated mushrooms, each with one true value outside the assumed spread (``OUTSIDE``)."""
    from dataclasses import replace

    bed = generate_bed(4, OUTSIDE_SEED, cluster_probability=0.0)
    m = cfg.mushroom
    specs = []
    for spec, change in zip(bed.mushrooms, OUTSIDE, strict=True):
        key, value = next(iter(change.items()))
        specs.append(replace(spec, material={key: value if key == "cap_lateral_friction" else value * getattr(m, key)}))
    return replace(bed, mushrooms=tuple(specs))


def check_trajectories(runs: Path) -> dict[str, object]:
    """Every pick's trajectory.json of the run, through the robot adapter's own file check (format,
    1 kHz spacing, at rest at every join, position, velocity, acceleration and jerk limits)."""
    from mushroom_harvest.robot.franka import check_limits, load_trajectory

    files = sorted(runs.rglob("trajectory.json"))
    bad = {}
    for f in files:
        try:
            problems = check_limits(load_trajectory(f))
        except ValueError as exc:
            problems = [str(exc)]
        if problems:
            bad[str(f.relative_to(runs))] = problems[:3]
    return {"files": len(files), "within_limits": len(files) - len(bad), "failures": bad}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--singles", type=int, default=20, help="single-mushroom beds")
    ap.add_argument("--clusters", type=int, default=4, help="clustered beds of 5-12")
    ap.add_argument("--samples", type=int, default=None, help="MPPI samples (default: config, 60)")
    ap.add_argument("--horizon", type=int, default=None, help="MPPI horizon (default: config, 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--engine", choices=["pybullet", "mujoco"], default=None, help="planner engine (default: config)")
    ap.add_argument("--world-spread", type=float, default=1.0,
                    help="the world's spreads as a multiple of the assumed ones")
    ap.add_argument("--outside", type=int, default=0, help="runs of the bed beyond the envelope")
    ap.add_argument("--uproot", choices=["open-loop", "closed-loop"], default="open-loop",
                    help="harvest.uproot_control: replay the plan, or re-plan every control period")
    ap.add_argument("--rough", type=int, default=0, help="rough beds with pins, harvested selectively")
    ap.add_argument("--pins", type=int, default=8, help="pins and small buttons on each rough bed")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one configuration value (repeatable), as the CLI's --set")
    ap.add_argument("--out", default="benchmarks/results/harvest.json")
    args = ap.parse_args()
    cfg = Config() if args.engine is None else Config().replace(mppi={"engine": args.engine})
    cfg = with_settings(cfg, args.set)
    h = cfg.harvest
    cfg = cfg.replace(harvest={"uproot_control": args.uproot,
                               "world_stiffness_spread": h.stiffness_spread * args.world_spread,
                               "world_yield_spread": h.yield_spread * args.world_spread,
                               "world_friction_spread": h.friction_spread * args.world_spread})
    if args.samples or args.horizon:
        cfg = cfg.replace(mppi={k: v for k, v in (("samples", args.samples), ("horizon", args.horizon)) if v})
    # per-bed run folders and reports (not committed)
    runs = Path("runs") / "benchmark_harvest" / Path(args.out).stem / f"seed{args.seed}"
    t0 = time.perf_counter()
    result = {"config": {"settings": args.set, "engine": cfg.mppi.engine, "samples": cfg.mppi.samples,
                         "horizon": cfg.mppi.horizon,
                         "after_detach": [cfg.mppi.samples_after_detach, cfg.mppi.horizon_after_detach],
                         "plan_yield_factor": cfg.harvest.plan_yield_factor, "detector": cfg.harvest.detector,
                         "uproot_control": cfg.harvest.uproot_control,
                         "assumed_spreads": {"stiffness": cfg.harvest.stiffness_spread,
                                             "yield": cfg.harvest.yield_spread,
                                             "friction": cfg.harvest.friction_spread},
                         "world_spreads": {"stiffness": cfg.harvest.world_stiffness_spread,
                                           "yield": cfg.harvest.world_yield_spread,
                                           "friction": cfg.harvest.world_friction_spread}},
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
    if args.rough:
        agg = evaluate_beds(cfg, args.rough, args.seed + 2, runs / "rough", min_mushrooms=4, max_mushrooms=8,
                            bed_options={"casing": "rough", "pins": args.pins})
        agg["pins_per_bed"] = args.pins
        result["rough"] = agg
        print(f"rough: ready {agg['ready_harvested']}/{agg['ready_total']} harvested "
              f"({agg['ready_harvest_rate']:.1%}), small {agg['left_standing']}/{agg['small_total']} left standing "
              f"({agg['small_disturbed']} disturbed, {agg['small_torn_out']} torn out), bruised {agg['bruised']}",
              flush=True)
    if args.outside:
        scene, per = outside_bed(cfg), []
        for k in range(args.outside):
            folder = runs / "outside" / f"run_{k}"
            summary = run_harvest(scene, cfg, folder, 9000 + k, False, None, label=f"outside {k + 1}/{args.outside}")
            summary["bed"] = k
            per.append(summary)
        agg = aggregate(per)
        agg["truth"] = [dict(spec.material) for spec in scene.mushrooms]
        result["outside"] = agg
        print(f"outside: {agg['harvested']} of {agg['mushrooms']} harvested, bruised {agg['bruise_rate']:.1%}",
              flush=True)
    result["trajectories"] = check_trajectories(runs)
    print(f"trajectories: {result['trajectories']['within_limits']} of {result['trajectories']['files']} within "
          "the Panda's limits", flush=True)
    result["wall_s"] = time.perf_counter() - t0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2, default=float))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
