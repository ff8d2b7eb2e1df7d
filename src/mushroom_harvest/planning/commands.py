"""``mushroom-harvest plan`` and ``mushroom-harvest abtest``: the MPPI uprooting planner from the
command line (paper section III-B, Fig. 7)."""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

import click
import numpy as np

from ..config import Config, ConfigError, load_config
from ..scene import Scene, load_scene, single_mushroom_scene
from .planner import PlanResult, Progress, plan_uprooting


def _progress_bar(label: str) -> tuple[Any, Progress]:
    """A rich progress bar with the live cost and root stress; returns (context, callback)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    live = "cost {task.fields[cost]:+.3f}  stress {task.fields[stress]:5.2f} kPa  {task.fields[state]}"
    bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                   TextColumn(live), TimeElapsedColumn(), transient=False)
    task = bar.add_task(label, total=1, cost=0.0, stress=0.0, state="attached")

    def callback(step: int, total: int, cost: float, stress_Pa: float, detached: bool) -> None:
        bar.update(task, completed=step, total=total, cost=cost, stress=stress_Pa / 1e3,
                   state="detached" if detached else "attached")

    return bar, callback


def _scene_and_target(scene_path: str | None, target: int | None) -> tuple[Scene, int]:
    if scene_path is None:
        if target not in (None, 0):
            raise ConfigError(f"--target {target}: without --scene the only mushroom has id 0")
        return single_mushroom_scene(), 0
    scene = load_scene(scene_path)
    if not scene.mushrooms:
        raise ConfigError(f"{scene_path}: the bed has no mushrooms")
    if target is None:
        target = min(scene.mushrooms, key=lambda m: float(np.linalg.norm(m.position[:2]))).id
    return scene, scene.by_id(target).id


def _configured(config_path: str | None, friction: float | None, samples: int | None,
                horizon: int | None, engine: str | None = None) -> Config:
    cfg = load_config(config_path)
    mppi: dict[str, Any] = {}
    if engine is not None:
        mppi["engine"] = engine
    if samples is not None:
        mppi["samples"] = samples
    if horizon is not None:
        mppi["horizon"] = horizon
    changes: dict[str, dict[str, Any]] = {"mppi": mppi}
    if friction is not None:
        changes["mushroom"] = {"cap_lateral_friction": friction}
    from ..provenance import note_config

    return note_config(cfg.replace(**changes))


def _camera(scene: Scene, target: int) -> Any:
    from ..sim.render import OrbitCamera

    spec = scene.by_id(target)
    return OrbitCamera(spec.cap_base_centre + np.array([0.0, 0.0, 0.02]), distance=0.3, yaw_deg=50.0,
                       pitch_deg=-15.0, width=480, height=360)


@click.command("plan")
@click.option("--scene", "scene_path", type=click.Path(dir_okay=False), default=None,
              help="bed file; default: one harvest-size mushroom")
@click.option("--target", type=int, default=None, help="id of the mushroom to uproot (default: nearest the centre)")
@click.option("--friction", type=float, default=None, help="override the cap friction c_c")
@click.option("--samples", type=int, default=None, help="MPPI samples K (default 60, Table III)")
@click.option("--horizon", type=int, default=None, help="MPPI horizon T in control steps (default 20)")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--workers", type=int, default=None, help="rollout processes (default: config, 0 = one per core)")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None)
@click.option("--engine", type=click.Choice(["mujoco", "pybullet"]), default=None,
              help="physics engine of the planner (default: config mppi.engine)")
@click.option("--video/--no-video", default=False, help="render the master simulation to DIR/plan.mp4 (PyBullet)")
@click.option("--out", type=click.Path(file_okay=False), required=True)
@click.option("--rerun", "rerun_path", type=click.Path(dir_okay=False), default=None,
              help="also write a Rerun recording (.rrd): the master's TCP, cap and hand over sim_time, each MPPI "
                   "update's sampled TCP paths coloured by cost, the grip, stress and cost time series")
def plan_cmd(scene_path: str | None, target: int | None, friction: float | None, samples: int | None,
             horizon: int | None, seed: int, workers: int | None, config_path: str | None, engine: str | None,
             video: bool, out: str, rerun_path: str | None = None) -> None:
    """Plan the uprooting of one mushroom with MPPI; write plan.json, plan.png (and plan.mp4)."""
    if rerun_path is not None:
        from ..report.recording import check_rrd_path

        check_rrd_path(rerun_path)
    cfg = _configured(config_path, friction, samples, horizon, engine)
    scene, target_id = _scene_and_target(scene_path, target)
    bar, callback = _progress_bar(f"planning mushroom {target_id}")
    with bar:
        result = plan_uprooting(scene, target_id, cfg, seed=seed,
                                workers=cfg.mppi.workers if workers is None else workers, progress=callback,
                                video_every=2 if video else 0, camera=_camera(scene, target_id) if video else None,
                                record_samples=rerun_path is not None)
    from ..report.plots import write_plan

    write_plan(result, Path(out), video)
    state = (f"detached at {result.detach_time_s:.2f} s by {result.motion}, tilt {result.tilt_at_detach_deg:.1f} deg"
             if result.detached else "not detached")
    click.echo(f"{state}; peak grip {result.peak_grip_force_N:.2f} N (f_safe {result.f_safe_N} N); "
               f"planning {result.planning_wall_s:.1f} s for {result.sim_time_s:.2f} s; wrote {out}/plan.json")
    if rerun_path is not None:
        from ..report.recording import Recording

        with Recording(rerun_path, name=f"plan mushroom {target_id}") as rec:
            rec.log_scene(scene)
            rec.log_plan(result)
        click.echo(f"wrote {rerun_path}")


def abtest_summary(results: dict[str, list[PlanResult]], f_safe_N: float) -> dict[str, Any]:
    """The AB test's verdict per seed and overall (the issue's acceptance rule)."""
    limit = 1.05 * f_safe_N
    per_seed = []
    for a, b in zip(results["A"], results["B"], strict=True):
        def ok_case(r: PlanResult, motion: str) -> bool:
            return r.detached and r.motion == motion and r.peak_grip_force_N <= limit
        tilt_a = a.tilt_at_detach_deg or 0.0
        tilt_b = b.tilt_at_detach_deg or 0.0
        per_seed.append({
            "seed": a.seed, "A": a.to_json(), "B": b.to_json(),
            "A_pull": ok_case(a, "pull"), "B_bend": ok_case(b, "bend"),
            "B_tilts_more": b.detached and a.detached and tilt_b > tilt_a,
        })
    passed = [s["A_pull"] and s["B_bend"] and s["B_tilts_more"] for s in per_seed]
    for s in per_seed:
        for case in ("A", "B"):
            s[case].pop("waypoints", None)
    return {
        "rule": "A (mu=1.0): detached, motion 'pull', peak grip <= 1.05 f_safe; B (mu=0.3): detached, "
                "motion 'bend', peak grip <= 1.05 f_safe, tilt at detachment above A's with the same seed",
        "seeds": [s["seed"] for s in per_seed], "passed_per_seed": passed, "passed": sum(passed),
        "of": len(passed),
        "median_planning_wall_s": statistics.median(r.planning_wall_s for rs in results.values() for r in rs),
        "per_seed": per_seed,
    }


def sized_mushroom(cap_diameter_m: float) -> Scene:
    """The default mushroom scaled to another harvest size: the cap height and stem diameter
    keep the default's proportions (0.44 and 1/3 of the cap), the stem stays 30 mm tall."""
    if not 0.02 <= cap_diameter_m <= 0.08:
        raise ConfigError(f"--cap-diameter = {cap_diameter_m}: must be 0.02 <= x <= 0.08 (m)")
    return single_mushroom_scene(cap_diameter=cap_diameter_m, cap_height=cap_diameter_m * 0.020 / 0.045,
                                 stem_diameter=cap_diameter_m / 3.0)


@click.command("abtest")
@click.option("--seeds", type=int, default=5, show_default=True, help="number of seeds (0, 1, ...)")
@click.option("--cap-diameter", type=float, default=0.045, show_default=True,
              help="cap diameter of the mushroom (m); the rest scales with it")
@click.option("--samples", type=int, default=None, help="MPPI samples K (default 60)")
@click.option("--horizon", type=int, default=None, help="MPPI horizon T (default 20)")
@click.option("--workers", type=int, default=None,
              help="rollout workers of each plan (default: config mppi.workers, 0 = one per core; 1 with --ray)")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None)
@click.option("--engine", type=click.Choice(["mujoco", "pybullet"]), default=None,
              help="physics engine of the planner (default: config mppi.engine)")
@click.option("--out", type=click.Path(file_okay=False), required=True)
@click.option("--ray", "ray_address", metavar="auto|local|ADDRESS", default=None,
              help="one Ray task per seed and case: auto = the Ray cluster this machine belongs to, or a private "
                   "local one (one CPU per core); local = always a private one; ADDRESS = that cluster (host:port "
                   "or ray://host:port), whose nodes need this package installed. The plans come back here, "
                   "where every file is written")
def abtest_cmd(seeds: int, cap_diameter: float, samples: int | None, horizon: int | None,
               workers: int | None, config_path: str | None, engine: str | None, out: str,
               ray_address: str | None = None) -> None:
    """The paper's AB test: case A cap friction 1.0, case B 0.3, all else equal, over seeds.

    Each (seed, case) is one plan: one after the other here, or one Ray task each with --ray (each
    plan then with 1 rollout worker unless --workers says otherwise); the summary is the same."""
    import os

    from ..parallel import check_ray, run_tasks
    from ..report.plots import plot_abtest, write_plan

    ray_address = check_ray(ray_address)
    if seeds < 1:
        raise ConfigError(f"--seeds = {seeds}: must be >= 1")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    scene, target = sized_mushroom(cap_diameter), 0
    live = ray_address is None
    jobs, cases = [], []
    for seed in range(seeds):
        for case, mu in (("A", 1.0), ("B", 0.3)):
            cfg = _configured(config_path, mu, samples, horizon, engine)
            plan_workers = (cfg.mppi.workers if live else 1) if workers is None else workers
            jobs.append((scene, target, cfg, seed, case, mu, plan_workers, live))
            cases.append((seed, case))
    results: dict[str, list[PlanResult | None]] = {"A": [None] * seeds, "B": [None] * seeds}
    for i, r in run_tasks(abtest_task, jobs, workers=os.cpu_count() or 1, ray=ray_address):
        seed, case = cases[i]
        write_plan(r, out_dir / f"seed{seed}_{case}", video=False)
        results[case][seed] = r
        click.echo(f"  seed {seed} case {case}: {r.motion or 'not detached'}, tilt "
                   f"{r.tilt_at_detach_deg or 0:.1f} deg, peak grip {r.peak_grip_force_N:.2f} N")
    done = {case: [r for r in rs if r is not None] for case, rs in results.items()}   # every plan (a failed one raised)
    summary = abtest_summary(done, done["A"][0].f_safe_N)
    summary["engine"] = cfg.mppi.engine
    summary["mushroom"] = scene.mushrooms[0].to_dict()
    summary["config"] = cfg.to_dict()   # case B's; case A's differs only in the cap friction
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_abtest(done["A"][0], done["B"][0], out_dir / "fig7.png")
    click.echo(f"AB test: {summary['passed']}/{summary['of']} seeds as the paper (A pulls, B bends); "
               f"wrote {out}/summary.json and {out}/fig7.png")


def abtest_task(scene: Scene, target: int, cfg: Config, seed: int, case: str, mu: float, workers: int,
                live: bool = True) -> PlanResult:
    """One plan of the AB test (a task: this process or a Ray worker): ``case`` with cap friction
    ``mu`` (already in ``cfg``) and ``seed``; with key frames for the Fig. 7-like figure for seed 0
    in PyBullet. ``live``: a progress bar (one plan at a time in this process)."""
    frames = seed == 0 and cfg.mppi.engine == "pybullet"
    opts: dict[str, Any] = {"video_every": 5 if frames else 0, "camera": _camera(scene, target) if frames else None}
    if not live:
        return plan_uprooting(scene, target, cfg, seed=seed, workers=workers, **opts)
    bar, callback = _progress_bar(f"seed {seed} case {case} (mu {mu})")
    with bar:
        return plan_uprooting(scene, target, cfg, seed=seed, workers=workers, progress=callback, **opts)
