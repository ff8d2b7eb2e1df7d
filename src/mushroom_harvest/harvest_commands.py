"""``mushroom-harvest harvest``, ``eval`` and the ``demo``: Algorithm 1 from the command line."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from .config import Config, ConfigError, load_config
from .evaluate import evaluate_beds, run_harvest
from .scene import load_scene


def configured(config_path: str | None, samples: int | None, detector: str | None,
               engine: str | None = None) -> Config:
    from .provenance import note_config

    cfg = load_config(config_path)
    if engine is not None:
        cfg = cfg.replace(mppi={"engine": engine})
    if samples is not None:
        cfg = cfg.replace(mppi={"samples": samples})
    if detector is not None:
        cfg = cfg.replace(harvest={"detector": detector})
    return note_config(cfg)


def echo_summary(summary: dict[str, Any], out: str) -> None:
    t = summary["time_per_mushroom_s"]
    if summary.get("executor") == "export":
        n = sum(p["status"] == "exported" for p in summary["pick_log"])
        click.echo(f"planned and exported {n} picks of {len(summary['mushrooms'])} mushrooms "
                   f"({summary['cycle_per_mushroom_s']['arm_motion']:.2f} s of arm motion each); nothing was "
                   f"executed: {out}/pick_NN/trajectory.json")
        return
    click.echo(f"harvested {summary['harvested']}/{len(summary['mushrooms'])} in {summary['picks']} picks; "
               f"success rate {summary['success_rate']:.0%}, bruise rate {summary['bruise_rate']:.0%}, "
               f"collateral {summary['collateral_detached']}; {t['total']:.1f} s per mushroom "
               f"({t['computation']:.1f} s computing, {t['robot_motion']:.1f} s robot); wall {summary['wall_s']:.0f} s")
    if summary.get("small_total"):   # selective harvesting: what became of the pins and buttons
        click.echo(f"ready: harvested {summary['ready_harvested']}/{summary['ready_total']}; small (left to grow): "
                   f"{summary['left_standing']} left standing, {summary['small_disturbed']} disturbed, "
                   f"{summary['small_torn_out']} torn out of {summary['small_total']}")
    click.echo(f"wrote {out}/summary.json, report.html" + (", harvest.mp4" if Path(out, "harvest.mp4").exists()
                                                           else "")
               + (f"; the 3D recording {summary['recording']} opens with: rerun {Path(out, summary['recording'])}"
                  if summary.get("recording") else ""))


_common = [
    click.option("--seed", type=int, default=0, show_default=True,
                 help="seed of the true parameters, the camera noise and the planners"),
    click.option("--samples", type=click.IntRange(1, 100000), default=None, help="MPPI samples K (default 60)"),
    click.option("--detector", type=click.Choice(["analytic", "vgn"]), default=None,
                 help="grasp detector (default: config harvest.detector)"),
    click.option("--workers", type=int, default=None, help="rollout processes (default: one per core)"),
    click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None),
    click.option("--engine", type=click.Choice(["mujoco", "pybullet"]), default=None,
                 help="physics engine of the planner (default: config mppi.engine)"),
]


def common(f: Callable[..., Any]) -> Callable[..., Any]:
    for option in reversed(_common):
        f = option(f)
    return f


#: What the command line says, besides "stopped", when a run is stopped early (set by the command).
STOP_HINT: list[str] = []


def note_stop_hint(out: str, resumable: bool) -> None:
    STOP_HINT[:] = [f"the finished picks' records are in {out}/ (summary.json, report.html)"
                    + (f"; continue with: mushroom-harvest harvest --resume {out}" if resumable else "")]


@click.command("harvest")
@click.option("--scene", "scene_path", type=click.Path(dir_okay=False), default=None, help="bed file (.yaml/.json)")
@click.option("--video/--no-video", default=True, show_default=True, help="render the real-world run")
@common
@click.option("--out", type=click.Path(file_okay=False), default=None, help="run folder (required with --scene)")
@click.option("--resume", "resume_dir", type=click.Path(file_okay=False, exists=True), default=None,
              help="continue the interrupted run in this folder (its bed, configuration and seed)")
@click.option("--rerun", "rerun_path", type=click.Path(dir_okay=False), default=None,
              help="also write a Rerun recording of the run (FILE.rrd)")
@click.option("--executor", type=click.Choice(["sim", "export"]), default="sim", show_default=True,
              help="sim: run the picks in the simulated cell; export: plan every mushroom of one scan in turn and "
                   "write OUT/pick_NN/trajectory.json without running them, for a robot stack (docs/franka.md)")
def harvest_cmd(scene_path: str | None, video: bool, seed: int, samples: int | None, detector: str | None,
                workers: int | None, config_path: str | None, engine: str | None, out: str | None,
                resume_dir: str | None, rerun_path: str | None, executor: str) -> None:
    """Harvest a bed: scan, detect, grasp, plan, move, execute, drop, rescan until none is left.

    Every pick leaves OUT/pick_NN/trajectory.json (1 kHz joint samples within the Panda's limits).
    The summary, the report and a resume record are written after every pick: a run stopped with
    Ctrl-C or SIGTERM keeps what it did, and --resume DIR continues it."""
    if resume_dir is not None:
        from .config import active_settings

        others = [opt for opt, v in (("--scene", scene_path), ("--config", config_path), ("--samples", samples),
                                     ("--detector", detector), ("--engine", engine),
                                     ("--set", active_settings() or None)) if v is not None]
        if others or out not in (None, resume_dir):
            raise ConfigError("--resume continues a run with its own bed, configuration and folder: give it "
                              f"without {', '.join(others) or 'another --out'}")
        from .pipeline import read_resume
        from .provenance import note_config

        note_stop_hint(resume_dir, True)
        note_config(Config.from_dict(read_resume(Path(resume_dir))["config"], where=f"{resume_dir}: config"))
        summary = run_harvest(None, None, Path(resume_dir), seed, video, workers, resume=True,
                              rerun=_rrd(rerun_path))
        echo_summary(summary, resume_dir)
        return
    if scene_path is None or out is None:
        raise ConfigError("harvest needs --scene and --out (or --resume DIR)")
    cfg = configured(config_path, samples, detector, engine)
    scene = load_scene(scene_path)
    note_stop_hint(out, executor == "sim")
    summary = run_harvest(scene, cfg, Path(out), seed, video and executor == "sim", workers, rerun=_rrd(rerun_path),
                          executor=executor)
    echo_summary(summary, out)


@click.command("redo-pick")
@click.argument("run", type=click.Path(file_okay=False, exists=True))
@click.option("--pick", "pick_no", type=click.IntRange(1, 100000), required=True,
              help="the pick to run again (pick_NN's number, from 1)")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="folder for the redone run")
@click.option("--workers", type=click.IntRange(0, 256), default=None, help="rollout workers (default: config)")
def redo_pick_cmd(run: str, pick_no: int, out: str, workers: int | None) -> None:
    """Run one pick of a recorded harvest run again: a fresh world with the picks before it replayed
    as they ran, the loop's record of attempts as they left it, then that pick with the run's bed,
    seed and configuration and any --set overrides (e.g. --set harvest.plan_force_margin=0.8).
    Without overrides it is the recorded pick again; with them, what they change in it."""
    from .pipeline import redo_pick

    recorded, redone = redo_pick(Path(run), pick_no - 1, Path(out), workers=workers,
                                 progress=lambda msg: click.echo(msg, err=True))

    def line(p: dict[str, Any]) -> str:
        plan = p.get("plan") or {}
        why = f" ({p['reason']})" if p.get("reason") else ""
        return (f"{p['status']}{why}; peak grip {p['peak_grip_force_N']:.2f} N"
                + (f"; the plan reached its goal: {plan['reached_goal']}" if plan else ""))

    click.echo(f"pick {pick_no} as recorded: {line(recorded)}")
    click.echo(f"pick {pick_no} redone:      " + (line(redone) if redone else "not made (the loop ended before it)"))
    click.echo(f"wrote {out}/summary.json, report.html")


def _rrd(path: str | None) -> Path | None:
    if path is None:
        return None
    from .report.recording import check_rrd_path

    return Path(check_rrd_path(path))


@click.command("eval")
@click.option("--beds", type=click.IntRange(1, 10000), default=5, show_default=True, help="generated beds")
@click.option("--min-mushrooms", type=click.IntRange(1, 100), default=5, show_default=True)
@click.option("--max-mushrooms", type=click.IntRange(1, 100), default=12, show_default=True)
@click.option("--singles/--clusters", default=False, help="one mushroom per bed instead of clustered beds of 5-12")
@common
@click.option("--out", type=click.Path(file_okay=False), required=True)
@click.option("--bed-workers", type=click.IntRange(1, 4096), default=None,
              help="beds harvested at once in local processes (default 1); with --ray: the CPUs of a private "
                   "local Ray cluster (default: one per core). Beds run in parallel plan with 1 rollout worker "
                   "each unless --workers says otherwise")
@click.option("--ray", "ray_address", metavar="auto|local|ADDRESS", default=None,
              help="one Ray task per bed: auto = the Ray cluster this machine belongs to, or a private local one; "
                   "local = always a private one; ADDRESS = that cluster (host:port or ray://host:port), whose "
                   "nodes need this package installed and --out on a filesystem they all share (each task "
                   "writes its bed's folder; eval.json is written here)")
def eval_cmd(beds: int, min_mushrooms: int, max_mushrooms: int, singles: bool, seed: int, samples: int | None,
             detector: str | None, workers: int | None, config_path: str | None, engine: str | None,
             out: str, bed_workers: int | None = None, ray_address: str | None = None) -> None:
    """The harvesting loop over generated beds, aggregated (success, bruises, collateral, time split).

    Each bed is one task, run one after the other (the default), in --bed-workers local processes
    or on Ray (--ray); the aggregate is the same whichever runs it."""
    from .parallel import check_ray

    if min_mushrooms > max_mushrooms:
        raise ConfigError(f"--min-mushrooms {min_mushrooms} > --max-mushrooms {max_mushrooms}")
    ray_address = check_ray(ray_address)
    cfg = configured(config_path, samples, detector, engine)
    STOP_HINT[:] = [f"the finished beds' run folders are in {out}/"]
    finished: list[int] = []

    def echo(summary: dict[str, Any], folder: Path) -> None:
        finished.append(summary["bed"])
        click.echo(f"bed {summary['bed'] + 1}/{beds} done ({len(finished)}/{beds} finished): ", nl=False)
        echo_summary(summary, str(folder))

    agg = evaluate_beds(cfg, beds, seed, Path(out), singles, min_mushrooms, max_mushrooms, workers, echo,
                        bed_workers=bed_workers, ray=ray_address)
    click.echo(f"{agg['mushrooms']} mushrooms on {beds} beds: success {agg['success_rate']:.1%}, harvested "
               f"{agg['harvest_rate']:.1%}, bruised {agg['bruise_rate']:.1%}, collateral {agg['collateral_rate']:.1%} "
               f"of neighbours; {agg['time_per_mushroom_s']['total']:.1f} s per mushroom; wrote {out}/eval.json, "
               "eval.png")


