"""The perception stage as a library (Algorithm 1 lines 2-4): ``perceive`` runs it with any
``Camera``, ``scan_scene`` with a simulated one on a bed, ``write_outputs`` writes a scan's files
(``mushroom-harvest scan`` is the command around them, ``commands.py``):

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

import numpy as np

from ..scene import Bed, Scene
from . import PerceptionConfig

if TYPE_CHECKING:  # the stage modules load Open3D and PyBullet: only when a scan runs
    from .camera import Camera, DepthFrame
    from .estimate import Detection, Plane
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
    casing: Plane | None = None              # the casing plane fitted to the fused cloud (RANSAC)
    times_s: dict[str, float] = field(default_factory=dict)
    cpu_s: dict[str, float] = field(default_factory=dict)

    @property
    def total_s(self) -> float:
        return float(sum(self.times_s.values()))

    def perceived_bed(self, cell: Bed) -> Bed:
        """The bed as this scan saw it: the cell's configured tray (its footprint) with the casing
        at the height of the fitted plane under the tray's centre, not at the configured height
        (which only aims the camera and bounds the fused region). The configured bed where the
        scan found no casing plane. Always a flat casing: the perception fits a plane, and the
        cell's configured (or a bed file's true) relief must not reach the planner."""
        from dataclasses import replace

        from ..casing import FLAT

        if self.casing is None or abs(self.casing.normal[2]) < 0.5:
            return replace(cell, casing=FLAT)
        return replace(cell, casing_height=float(-self.casing.offset / self.casing.normal[2]), casing=FLAT)


def perceive(camera: Camera, bed: Bed, cfg: PerceptionConfig, seed: int = 0, views: int | None = None,
             progress: Callable[[str], None] | None = None) -> PerceptionResult:
    """Algorithm 1 lines 2-4 with any camera: scan, ICP, TSDF fusion, pose estimation.

    ``seed`` drives the kinematic pose errors (its own stream, apart from the camera's noise)."""
    from .estimate import estimate_mushrooms, fit_casing_plane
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
    casing = fit_casing_plane(fused.points, cfg.estimate.plane_threshold_m, seed)[0] if len(fused.points) >= 100 \
        else None
    detections = estimate_mushrooms(fused.points, cfg.estimate, seed=seed, casing=casing)
    stop("estimation")
    return PerceptionResult(detections, fused, frames, refined, casing, times, cpu)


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
