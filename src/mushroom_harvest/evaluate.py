"""The harvesting loop as a library, beside Algorithm 1 itself (``pipeline.harvest``): one bed
with a live status line and its run folder (``run_harvest``), many generated beds aggregated
(``evaluate_beds``), the shipped demo bed. ``harvest_commands.py`` is the command line around it,
``benchmarks/harvest.py`` a user of it."""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from importlib import resources
from pathlib import Path
from typing import Any

from .config import Config
from .scene import Scene, generate_bed, load_scene

DEMO_BED = "demo_bed.yaml"


def demo_scene() -> Scene:
    """The bed shipped with the package for ``mushroom-harvest demo``."""
    with resources.as_file(resources.files("mushroom_harvest") / "data" / DEMO_BED) as path:
        return load_scene(path)


def run_harvest(scene: Scene | None, cfg: Config | None, out: Path, seed: int, video: bool, workers: int | None,
                label: str = "harvest", resume: bool = False, rerun: Path | None = None,
                executor: str = "sim", live: bool = True) -> dict[str, Any]:
    """The loop with a live status line; writes summary.json and report.html into ``out`` after every
    pick, harvest.mp4 at the end. ``resume``: continue the run recorded in ``out`` (``scene`` and
    ``cfg`` are then the record's, and None is fine). ``rerun``: also a Rerun recording there.
    ``live`` off: no status line and no log (a bed run beside others, whose driver reports it)."""
    from rich.console import Console

    from .files import write_atomic
    from .pipeline import harvest, resume_harvest
    from .report.harvest import report_html

    out.mkdir(parents=True, exist_ok=True)
    console = Console(stderr=True, log_path=False)
    t0 = time.perf_counter()
    with console.status(f"[bold]{label}: starting") if live else contextlib.nullcontext() as status:
        def note(msg: str) -> None:
            if status is None:
                return
            status.update(f"[bold]{label}[/bold] ({time.perf_counter() - t0:.0f} s): {msg}")
            if msg.endswith(("harvested", "not detached", "lost", "exported")) or "unreachable" in msg:
                console.log(msg)

        if resume:
            result = resume_harvest(out, progress=note, workers=workers, rerun=rerun)
        else:
            assert scene is not None and cfg is not None
            result = harvest(scene, cfg, seed=seed, out=out, video=video, progress=note, workers=workers,
                             rerun=rerun, executor=executor)
    summary = json.loads((out / "summary.json").read_text())   # the loop's last record of the run
    video_name = None
    if result.frames:
        from .pipeline import VIDEO_PERIOD_S
        from .report.video import write_video

        write_video(out / "harvest.mp4", result.frames, fps=1.0 / VIDEO_PERIOD_S)
        video_name = "harvest.mp4"
    if rerun is not None:
        summary["recording"] = os.path.relpath(rerun, out)
        write_atomic(out / "summary.json", json.dumps(summary, indent=2, default=float))
    write_atomic(out / "report.html", report_html(summary, video_name))
    return summary


def evaluate_beds(cfg: Config, beds: int, seed: int, root: Path, singles: bool = False, min_mushrooms: int = 5,
                  max_mushrooms: int = 12, workers: int | None = None,
                  echo: Any = None, bed_workers: int | None = None, ray: str | None = None,
                  bed_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Harvest ``beds`` generated beds (bed b: seed ``seed * 1000 + b``, true parameters perturbed with
    the same seed); write each bed's run folder, ``eval.json`` and ``eval.png`` under ``root``.
    ``bed_options``: more of ``BedGenerator``'s fields for every bed (e.g. ``casing="rough"``,
    ``pins=8``).

    Each bed is one task (``bed_task``, ``parallel.run_tasks``): one after the other here (the
    default), in ``bed_workers`` local processes, or one Ray task per bed with ``ray`` (``auto``,
    ``local`` or a cluster address; a private local cluster gets ``bed_workers`` CPUs, default
    one per core). ``workers`` is the rollout workers of each bed's planner (None: ``mppi.workers``
    for beds one after the other, 1 when beds run in parallel, so that the CPUs are not
    oversubscribed; Open3D's threads are then 1 as well, ``threads.open3d_threads``).

    Each task writes its bed's folder ``root/bed_XXX`` itself: on a Ray cluster of several
    machines ``root`` must be on a filesystem they all share, at the same path. The beds'
    summaries come back here and are aggregated in bed order, so which bed finishes first never
    changes ``eval.json`` and ``eval.png``, written here. ``echo(summary, folder)``: each bed as
    it finishes (``summary["bed"]`` its index)."""
    from .parallel import check_ray, run_tasks
    from .report.harvest import plot_eval, write_json

    ray = check_ray(ray)
    parallel = ray is not None or (bed_workers or 1) > 1
    plan = bed_plan(beds, seed, singles, min_mushrooms, max_mushrooms)
    where = Path(root).absolute() if parallel else Path(root)   # a task's working folder need not be this one's
    per_bed_workers = workers if workers is not None or not parallel else 1
    argv = list(sys.argv)
    threads = 1 if parallel else None   # Open3D's too: one CPU per bed (and the same scan every time: threads.py)
    jobs = [(cfg, b, beds, n, bed_seed, singles, where / f"bed_{b:03d}", per_bed_workers, not parallel, argv,
             threads, bed_options) for b, (n, bed_seed) in enumerate(plan)]
    cpus = bed_workers or ((os.cpu_count() or 1) if ray is not None else 1)
    per_bed: list[dict[str, Any] | None] = [None] * beds
    for b, summary in run_tasks(bed_task, jobs, workers=cpus, ray=ray):
        per_bed[b] = summary
        if echo is not None:
            echo(summary, root / f"bed_{b:03d}")
    done = [s for s in per_bed if s is not None]   # every bed (one that failed raised)
    agg = aggregate(done)
    agg.update({"beds": beds, "seed": seed, "singles": singles, "samples": cfg.mppi.samples,
                "horizon": cfg.mppi.horizon, "detector": cfg.harvest.detector, "engine": cfg.mppi.engine})
    write_json(root / "eval.json", agg)
    plot_eval(done, root / "eval.png")
    return agg


def bed_plan(beds: int, seed: int, singles: bool = False, min_mushrooms: int = 5,
             max_mushrooms: int = 12) -> list[tuple[int, int]]:
    """``evaluate_beds``'s beds as (mushrooms, bed seed): each count drawn in turn from ``seed``'s
    generator (1 for singles), bed b generated from seed ``seed * 1000 + b`` (``bed_scene``)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    sizes = [1 if singles else int(rng.integers(min_mushrooms, max_mushrooms + 1)) for _ in range(beds)]
    return [(n, seed * 1000 + b) for b, n in enumerate(sizes)]


def bed_scene(n: int, bed_seed: int, singles: bool = False, bed_options: dict[str, Any] | None = None) -> Scene:
    """One of ``evaluate_beds``'s beds (``bed_plan``): a single mushroom's bed has no clusters."""
    options = bed_options or {}
    return generate_bed(n, bed_seed, **({"cluster_probability": 0.0, **options} if singles else options))


def bed_task(cfg: Config, b: int, beds: int, n: int, bed_seed: int, singles: bool, folder: Path,
             workers: int | None, live: bool = True, argv: list[str] | None = None,
             threads: int | None = None, bed_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """One bed of ``evaluate_beds`` (a task: this process, a local process or a Ray worker): generate
    bed ``b`` of ``n`` mushrooms from ``bed_seed``, harvest it into ``folder`` (its bed.yaml, the
    run's files and its run.json, written here) and return its summary with ``summary["bed"] = b``.
    ``live``: the run's status line; ``argv``: the command line the run.json records (the driver's,
    not a worker's); ``threads``: at most that many for Open3D (None: all cores); ``bed_options``:
    the generator's (``evaluate_beds``)."""
    from .threads import open3d_threads

    with open3d_threads(threads):
        return _bed(cfg, b, beds, n, bed_seed, singles, folder, workers, live, argv, bed_options or {})


def _bed(cfg: Config, b: int, beds: int, n: int, bed_seed: int, singles: bool, folder: Path,
         workers: int | None, live: bool, argv: list[str] | None, bed_options: dict[str, Any]) -> dict[str, Any]:
    from .provenance import RUN_FILE, run_record, write_run_json

    scene = bed_scene(n, bed_seed, singles, bed_options)
    folder.mkdir(parents=True, exist_ok=True)
    scene.save(folder / "bed.yaml")
    t0, status = time.perf_counter(), "failed"
    try:
        summary = run_harvest(scene, cfg, folder, bed_seed, False, workers, label=f"bed {b + 1}/{beds}", live=live)
        status = "completed"
    except KeyboardInterrupt:
        status = "stopped"
        raise
    finally:
        write_run_json(folder / RUN_FILE, run_record(cfg, {"bed": b, "bed_seed": bed_seed, "singles": singles,
                                                       "bed_options": bed_options},
                                                     time.perf_counter() - t0, status, argv=argv))
    summary["bed"] = b
    return summary


def aggregate(per_bed: list[dict[str, Any]]) -> dict[str, Any]:
    """Totals over beds: rates per mushroom, collateral per neighbour, mean time per harvested mushroom."""
    ms = [m for b in per_bed for m in b["mushrooms"]]
    n = len(ms)
    harvested = sum(m["harvested"] for m in ms)
    neighbours = sum(max(len(b["mushrooms"]) - 1, 0) for b in per_bed)
    collateral = sum(b["collateral_detached"] for b in per_bed)
    split: dict[str, float] = {}
    robot = compute = 0.0
    for b in per_bed:
        h = max(b["harvested"], 1)
        t = b["time_per_mushroom_s"]
        robot += t["robot_motion"] * h
        compute += t["computation"] * h
        for k, v in t["split"].items():
            split[k] = split.get(k, 0.0) + v * h
    hv = max(harvested, 1)
    cycle: dict[str, Any] = {"arm_motion_split": {}}
    for b in per_bed:
        h = max(b["harvested"], 1)
        for k, v in b.get("cycle_per_mushroom_s", {}).items():
            if k == "arm_motion_split":
                for seg, sv in v.items():
                    cycle[k][seg] = cycle[k].get(seg, 0.0) + sv * h / hv
            elif isinstance(v, (int, float)):
                cycle[k] = cycle.get(k, 0.0) + v * h / hv
            else:
                cycle[k] = v
    return {
        "mushrooms": n, "harvested": harvested,
        "success_rate": sum(m["harvested"] and not m["bruised"] for m in ms) / n if n else 0.0,
        "harvest_rate": harvested / n if n else 0.0,
        "bruise_rate": sum(m["bruised"] for m in ms) / n if n else 0.0,
        "collateral_detached": collateral, "neighbours": neighbours,
        "collateral_rate": collateral / neighbours if neighbours else 0.0,
        "time_per_mushroom_s": {"computation": compute / hv, "robot_motion": robot / hv,
                                "total": (compute + robot) / hv, "split": {k: v / hv for k, v in split.items()}},
        "cycle_per_mushroom_s": cycle,
        "wall_s": sum(b["wall_s"] for b in per_bed),
        "per_bed": [{k: b[k] for k in ("bed", "success_rate", "harvested", "collateral_detached", "wall_s")}
                    | {"mushrooms": len(b["mushrooms"])}
                    | {k: b[k] for k in ("ready_total", "ready_harvested", "small_total", "left_standing",
                                         "small_torn_out") if k in b} for b in per_bed],
        **selective_totals(per_bed),
    }


SELECTIVE_KEYS = ("ready_total", "ready_harvested", "small_total", "left_standing", "small_disturbed", "small_torn_out")


def selective_totals(per_bed: list[dict[str, Any]]) -> dict[str, Any]:
    """Selective harvesting's counts summed over beds (``pipeline.selective_counts``; beds without
    them count nothing), the bruised mushrooms, and the rates: ready caps harvested, small ones
    left standing (neither disturbed nor torn out)."""
    out: dict[str, Any] = {k: sum(int(b.get(k, 0)) for b in per_bed) for k in SELECTIVE_KEYS}
    out["bruised"] = sum(m["bruised"] for b in per_bed for m in b["mushrooms"])
    out["ready_harvest_rate"] = out["ready_harvested"] / out["ready_total"] if out["ready_total"] else 0.0
    out["small_left_rate"] = out["left_standing"] / out["small_total"] if out["small_total"] else 1.0
    return out
