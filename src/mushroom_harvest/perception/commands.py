"""``mushroom-harvest scan``: scan a bed, fuse, estimate every mushroom, write the results; the
stage itself is ``perceive.py`` (library), this module only the command around it."""

from __future__ import annotations

from pathlib import Path

import click

from ..config import load_config
from ..scene import load_scene
from .perceive import STAGES, scan_scene, write_outputs


@click.command("scan")
@click.option("--scene", "scene_path", type=click.Path(dir_okay=False), required=True, help="bed file (.yaml/.json)")
@click.option("--views", type=click.IntRange(1, 100), default=None, help="number of camera poses (default: 6)")
@click.option("--noise/--no-noise", default=True, show_default=True, help="the depth camera's noise model")
@click.option("--seed", type=int, default=0, show_default=True, help="seed of the noise and the pose errors")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="configuration file (YAML); its perception: section applies")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="output folder")
@click.option("--rerun", "rerun_path", type=click.Path(dir_okay=False), default=None,
              help="also write a Rerun recording (.rrd): the cloud, the TSDF surface, the views, the detections "
                   "and the bed file's mushrooms")
def scan_cmd(scene_path: str, views: int | None, noise: bool, seed: int, config_path: str | None, out: str,
             rerun_path: str | None = None) -> None:
    """Scan a bed with the simulated RGB-D camera, fuse (ICP + TSDF) and estimate every mushroom."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    if rerun_path is not None:
        from ..report.recording import check_rrd_path

        check_rrd_path(rerun_path)
    scene = load_scene(scene_path)
    full = load_config(config_path)
    cfg = full.perception
    if not noise:
        cfg = cfg.replace(noise={"model": "none"})
    console = Console(stderr=True, log_path=False)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=console, transient=True) as bar:
        task = bar.add_task("render", total=len(STAGES) + 1)
        labels = dict(zip(STAGES, (*STAGES[1:], "writing"), strict=True))

        def step(stage: str) -> None:
            bar.update(task, advance=1, description=labels[stage])

        result = scan_scene(scene, cfg, seed=seed, views=views, progress=step,
                            ready_diameter_m=full.harvest.min_cap_diameter_m)
        metrics = write_outputs(result, scene, Path(out))
        bar.update(task, advance=1)
    times = "  ".join(f"{k} {v:.2f} s" for k, v in result.times_s.items())
    ready = sum(d.ready for d in result.detections)
    click.echo(f"{len(result.detections)} mushrooms detected ({ready} ready); {times}; total {result.total_s:.2f} s")
    if metrics is not None:
        click.echo(f"recall {metrics['recall']:.3f}  precision {metrics['precision']:.3f}  "
                   f"apex error median {metrics['apex_error_mm']['median']} mm  "
                   f"axis error median {metrics['axis_error_deg']['median']} deg  "
                   f"cap diameter error median {metrics['cap_diameter_error_mm']['median']} mm")
    click.echo(f"wrote {out}/detections.json, cloud.ply, tsdf.npy, detections.png"
               + (", metrics.json" if metrics is not None else ""))
    if rerun_path is not None:
        from ..report.recording import Recording

        with Recording(rerun_path, name=f"scan {scene_path}") as rec:
            rec.log_scene(scene)
            rec.log_perception(result)
        click.echo(f"wrote {rerun_path}")
