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
    cfg = load_config(config_path) if config_path else Config()
    if engine is not None:
        cfg = cfg.replace(mppi={"engine": engine})
    if samples is not None:
        cfg = cfg.replace(mppi={"samples": samples})
    if detector is not None:
        cfg = cfg.replace(harvest={"detector": detector})
    return cfg


def echo_summary(summary: dict[str, Any], out: str) -> None:
    t = summary["time_per_mushroom_s"]
    click.echo(f"harvested {summary['harvested']}/{len(summary['mushrooms'])} in {summary['picks']} picks; "
               f"success rate {summary['success_rate']:.0%}, bruise rate {summary['bruise_rate']:.0%}, "
               f"collateral {summary['collateral_detached']}; {t['total']:.1f} s per mushroom "
               f"({t['computation']:.1f} s computing, {t['robot_motion']:.1f} s robot); wall {summary['wall_s']:.0f} s")
    click.echo(f"wrote {out}/summary.json, report.html" + (", harvest.mp4" if Path(out, "harvest.mp4").exists()
                                                           else ""))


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


@click.command("harvest")
@click.option("--scene", "scene_path", type=click.Path(dir_okay=False), required=True, help="bed file (.yaml/.json)")
@click.option("--video/--no-video", default=True, show_default=True, help="render the real-world run")
@common
@click.option("--out", type=click.Path(file_okay=False), required=True)
def harvest_cmd(scene_path: str, video: bool, seed: int, samples: int | None, detector: str | None,
                workers: int | None, config_path: str | None, engine: str | None, out: str) -> None:
    """Harvest a bed: scan, detect, grasp, plan, move, execute, drop, rescan until none is left."""
    cfg = configured(config_path, samples, detector, engine)
    summary = run_harvest(load_scene(scene_path), cfg, Path(out), seed, video, workers)
    echo_summary(summary, out)


@click.command("eval")
@click.option("--beds", type=click.IntRange(1, 10000), default=5, show_default=True, help="generated beds")
@click.option("--min-mushrooms", type=click.IntRange(1, 100), default=5, show_default=True)
@click.option("--max-mushrooms", type=click.IntRange(1, 100), default=12, show_default=True)
@click.option("--singles/--clusters", default=False, help="one mushroom per bed instead of clustered beds of 5-12")
@common
@click.option("--out", type=click.Path(file_okay=False), required=True)
def eval_cmd(beds: int, min_mushrooms: int, max_mushrooms: int, singles: bool, seed: int, samples: int | None,
             detector: str | None, workers: int | None, config_path: str | None, engine: str | None,
             out: str) -> None:
    """The harvesting loop over generated beds, aggregated (success, bruises, collateral, time split)."""
    if min_mushrooms > max_mushrooms:
        raise ConfigError(f"--min-mushrooms {min_mushrooms} > --max-mushrooms {max_mushrooms}")
    cfg = configured(config_path, samples, detector, engine)
    agg = evaluate_beds(cfg, beds, seed, Path(out), singles, min_mushrooms, max_mushrooms, workers,
                        lambda summary, folder: echo_summary(summary, str(folder)))
    click.echo(f"{agg['mushrooms']} mushrooms on {beds} beds: success {agg['success_rate']:.1%}, harvested "
               f"{agg['harvest_rate']:.1%}, bruised {agg['bruise_rate']:.1%}, collateral {agg['collateral_rate']:.1%} "
               f"of neighbours; {agg['time_per_mushroom_s']['total']:.1f} s per mushroom; wrote {out}/eval.json, "
               "eval.png")


