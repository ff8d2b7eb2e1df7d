"""``mushroom-harvest scan``: scan a bed, fuse, estimate every mushroom, write the results.

``perceive`` is the stage as a library call (a ``Camera`` in, detections out), ``scan_scene`` the
simulated "real world" around it (a ``BedSim`` and a ``SimulatedDepthCamera``); the command is a
thin shell that writes the files:

- ``DIR/detections.json``: ``{"mushrooms": [{"apex", "axis", "cap_diameter", "score"}, ...]}``
  (world frame, metres, unit axis);
- ``DIR/cloud.ply``: the fused point cloud with normals;
- ``DIR/tsdf.npy``: VGN's 40^3 grid (fusion.py has its frame and value convention);
- ``DIR/detections.png``: the detections over the cloud, top and perspective views;
- ``DIR/metrics.json`` (when the bed has ground truth, i.e. mushrooms): the evaluation and the
  per-stage times.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import click
import numpy as np

from ..config import ConfigError, read_yaml
from ..scene import Bed, Scene, load_scene
from . import PerceptionConfig

if TYPE_CHECKING:  # the stage modules load Open3D and PyBullet: only when a scan runs
    from .camera import Camera, DepthFrame
    from .estimate import Detection
    from .fusion import Fusion

STAGES = ("render", "icp", "fusion", "estimation")


@dataclass
class PerceptionResult:
    """What one scan gives: detections, the fused data, the frames, and the wall-clock and CPU
    time of each stage (s; CPU time counts every thread of the process)."""

    detections: list[Detection]
    fusion: Fusion
    frames: list[DepthFrame]
    poses: list[np.ndarray]                  # refined T_world_camera of each frame
    times_s: dict[str, float] = field(default_factory=dict)
    cpu_s: dict[str, float] = field(default_factory=dict)

    @property
    def total_s(self) -> float:
        return float(sum(self.times_s.values()))


def perceive(camera: Camera, bed: Bed, cfg: PerceptionConfig, seed: int = 0, views: int | None = None,
             progress: Callable[[str], None] | None = None) -> PerceptionResult:
    """Algorithm 1 lines 2-4 with any camera: scan, ICP, TSDF fusion, pose estimation.

    ``seed`` drives the kinematic pose errors (its own stream, apart from the camera's noise)."""
    from .estimate import estimate_mushrooms
    from .fusion import bed_box, fuse
    from .scan import PoseErrorModel, arc_poses, capture_scan, refine_poses

    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    note = progress or (lambda _stage: None)
    times: dict[str, float] = {}
    cpu: dict[str, float] = {}
    clock: list[float] = []

    def start() -> None:
        clock[:] = [time.perf_counter(), time.process_time()]

    def stop(stage: str) -> None:
        times[stage] = time.perf_counter() - clock[0]
        cpu[stage] = time.process_time() - clock[1]
        note(stage)

    start()
    poses = arc_poses(cfg.scan, bed, views)
    errors = PoseErrorModel(cfg.scan.pose_sigma_m, cfg.scan.pose_sigma_deg)
    frames = capture_scan(camera, poses, errors, rng)
    stop("render")
    start()
    refined = refine_poses(frames, cfg.scan, crop=bed_box(bed))
    stop("icp")
    start()
    fused = fuse(frames, refined, bed, cfg.fusion)
    stop("fusion")
    start()
    detections = estimate_mushrooms(fused.points, cfg.estimate, seed=seed)
    stop("estimation")
    return PerceptionResult(detections, fused, frames, refined, times, cpu)


def scan_scene(scene: Scene, cfg: PerceptionConfig | None = None, seed: int = 0, views: int | None = None,
               progress: Callable[[str], None] | None = None) -> PerceptionResult:
    """Build the bed as the simulated "real world" and run ``perceive`` on it with a simulated camera."""
    from ..sim.world import BedSim
    from .camera import SimulatedDepthCamera

    cfg = cfg or PerceptionConfig()
    with BedSim(scene) as sim:
        camera = SimulatedDepthCamera(sim, cfg, seed=np.random.SeedSequence([seed, 0]))
        return perceive(camera, scene.bed, cfg, seed=seed, views=views, progress=progress)


def detections_json(detections: Sequence[Detection]) -> dict[str, object]:
    return {"mushrooms": [{k: v for k, v in d.to_dict().items() if k != "cap_height"} for d in detections]}


def write_outputs(result: PerceptionResult, scene: Scene, out: Path, plot: bool = True) -> dict[str, object] | None:
    """Write the files of a scan into ``out``; return the metrics when the bed has ground truth."""
    import open3d as o3d

    from .metrics import evaluate

    out.mkdir(parents=True, exist_ok=True)
    (out / "detections.json").write_text(json.dumps(detections_json(result.detections), indent=2))
    o3d.io.write_point_cloud(str(out / "cloud.ply"), result.fusion.point_cloud())
    result.fusion.vgn.save(str(out / "tsdf.npy"))
    if plot:
        from .plot import plot_detections

        plot_detections(result.fusion.points, result.detections, out / "detections.png", truth=scene)
    if not scene.mushrooms:
        return None
    metrics = evaluate(result.detections, scene).to_dict()
    metrics["times_s"] = {k: round(v, 4) for k, v in result.times_s.items()}
    metrics["total_s"] = round(result.total_s, 4)
    metrics["cpu_s"] = {k: round(v, 4) for k, v in result.cpu_s.items()}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


@click.command("scan")
@click.option("--scene", "scene_path", type=click.Path(dir_okay=False), required=True, help="bed file (.yaml/.json)")
@click.option("--views", type=click.IntRange(1, 100), default=None, help="number of camera poses (default: 6)")
@click.option("--noise/--no-noise", default=True, show_default=True, help="the depth camera's noise model")
@click.option("--seed", type=int, default=0, show_default=True, help="seed of the noise and the pose errors")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="perception parameters (YAML: camera, noise, scan, fusion, estimate sections)")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="output folder")
def scan_cmd(scene_path: str, views: int | None, noise: bool, seed: int, config_path: str | None, out: str) -> None:
    """Scan a bed with the simulated depth camera, fuse (ICP + TSDF) and estimate every mushroom."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    scene = load_scene(scene_path)
    data = read_yaml(config_path) if config_path else None
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{config_path}: expected a mapping of perception sections")
    cfg = PerceptionConfig.from_dict(data, where=config_path or "perception")
    if not noise:
        cfg = cfg.replace(noise={"model": "none"})
    console = Console(stderr=True)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=console, transient=True) as bar:
        task = bar.add_task("render", total=len(STAGES) + 1)
        labels = dict(zip(STAGES, (*STAGES[1:], "writing"), strict=True))

        def step(stage: str) -> None:
            bar.update(task, advance=1, description=labels[stage])

        result = scan_scene(scene, cfg, seed=seed, views=views, progress=step)
        metrics = write_outputs(result, scene, Path(out))
        bar.update(task, advance=1)
    times = "  ".join(f"{k} {v:.2f} s" for k, v in result.times_s.items())
    click.echo(f"{len(result.detections)} mushrooms detected; {times}; total {result.total_s:.2f} s")
    if metrics is not None:
        click.echo(f"recall {metrics['recall']:.3f}  precision {metrics['precision']:.3f}  "
                   f"apex error median {metrics['apex_error_mm']['median']} mm  "
                   f"axis error median {metrics['axis_error_deg']['median']} deg  "
                   f"cap diameter error median {metrics['cap_diameter_error_mm']['median']} mm")
    click.echo(f"wrote {out}/detections.json, cloud.ply, tsdf.npy, detections.png"
               + (", metrics.json" if metrics is not None else ""))
