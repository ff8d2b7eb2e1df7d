"""The perception stage as a library (Algorithm 1 lines 2-4): ``perceive`` runs it with any
``Camera``, ``scan_scene`` with a simulated one on a bed, ``write_outputs`` writes a scan's files
(``mushroom-harvest scan`` is the command around them, ``commands.py``):

- ``DIR/detections.json``: ``{"mushrooms": [{"apex", "axis", "cap_diameter", "score", "ready"}, ...]}``
  (world frame, metres, unit axis; ``ready``: the cap is at least ``harvest.min_cap_diameter_m``);
- ``DIR/cloud.ply``: the fused point cloud with normals (and colours, from a colour camera);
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

from ..casing import GRID_SPACING_M
from ..scene import Bed, Scene
from . import PerceptionConfig

if TYPE_CHECKING:  # the stage modules load Open3D and PyBullet: only when a scan runs
    from .camera import Camera, DepthFrame
    from .estimate import Detection, Plane
    from .fusion import Fusion
    from .ground import LocalCasing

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
    ground: Plane | LocalCasing | None = None  # the casing heights were measured from: the plane, or a local surface

    @property
    def total_s(self) -> float:
        return float(sum(self.times_s.values()))

    def perceived_bed(self, cell: Bed) -> Bed:
        """The bed as this scan saw it: the cell's configured tray (its footprint) with the casing
        the scan measured, never the configured or a bed file's true one (the configured height
        only aims the camera and bounds the fused region). A flat scan (heights measured from the
        RANSAC plane) gives a flat casing at the plane's height under the tray's centre, as
        always; a rough one a ``grid`` casing (``casing.py``) holding the perceived surface
        (``ground.LocalCasing``) sampled at its own cell over the tray plus ``CASING_MARGIN_M``
        each side, ``casing_height`` its mean over the tray, so the planner's engines model the
        relief the camera saw. The configured bed, flat, where the scan found no casing plane."""
        from dataclasses import replace

        from ..casing import CASING_MARGIN_M, FLAT, grid_casing
        from .ground import LocalCasing

        if self.casing is None or abs(self.casing.normal[2]) < 0.5:
            return replace(cell, casing=FLAT)
        if not isinstance(self.ground, LocalCasing):
            return replace(cell, casing_height=float(-self.casing.offset / self.casing.normal[2]), casing=FLAT)
        step = float(np.clip(self.ground.surface.cell_m, *GRID_SPACING_M))
        half = np.asarray(cell.size, dtype=float) / 2.0
        n = np.ceil(2.0 * (half + CASING_MARGIN_M) / step).astype(int) + 1
        x, y = ((np.arange(k) - 0.5 * (k - 1)) * step for k in n)
        z = self.ground.world_z(x[None, :], y[:, None])
        inside = (np.abs(x)[None, :] <= half[0]) & (np.abs(y)[:, None] <= half[1])
        base = float(z[inside].mean())
        return replace(cell, casing_height=base, casing=grid_casing(step, z - base))


def perceive(camera: Camera, bed: Bed, cfg: PerceptionConfig, seed: int = 0, views: int | None = None,
             progress: Callable[[str], None] | None = None,
             ready_diameter_m: float | None = None) -> PerceptionResult:
    """Algorithm 1 lines 2-4 with any camera: scan, ICP, TSDF fusion, pose estimation.

    ``seed`` drives the kinematic pose errors (its own stream, apart from the camera's noise).
    Heights are measured from the casing the scan shows: its RANSAC plane, or where the casing is
    not flat a local surface (``ground.py``); with colour frames, colour is a cue (``colour.py``).
    A detection is ``ready`` from ``ready_diameter_m`` on (default ``harvest.min_cap_diameter_m``'s)."""
    from .estimate import estimate_mushrooms, fit_casing_plane, mark_ready
    from .fusion import bed_box, fuse
    from .ground import casing_and_colours
    from .scan import PoseErrorModel, arc_poses, capture_scan, one_thread, refine_poses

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

    with one_thread():   # the same seed, the same result (scan.one_thread)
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
        ground, like = (None, None) if casing is None else \
            casing_and_colours(fused.points, fused.colors, casing, cfg.estimate)
        detections = estimate_mushrooms(fused.points, cfg.estimate, seed=seed, casing=ground, cap_like=like)
        detections = mark_ready(detections, default_ready_diameter() if ready_diameter_m is None else ready_diameter_m)
        stop("estimation")
    return PerceptionResult(detections, fused, frames, refined, casing, times, cpu, ground=ground)


def default_ready_diameter() -> float:
    """``harvest.min_cap_diameter_m``'s default: the grower's rule a detection is ``ready`` by."""
    from ..config import HarvestConfig

    return HarvestConfig().min_cap_diameter_m


def scan_scene(scene: Scene, cfg: PerceptionConfig | None = None, seed: int = 0, views: int | None = None,
               progress: Callable[[str], None] | None = None,
               ready_diameter_m: float | None = None) -> PerceptionResult:
    """Build the bed as the simulated "real world" and run ``perceive`` on it with a simulated camera."""
    from ..sim.world import BedSim
    from .camera import SimulatedDepthCamera

    cfg = cfg or PerceptionConfig()
    with BedSim(scene) as sim:
        camera = SimulatedDepthCamera(sim, cfg, seed=np.random.SeedSequence([seed, 0]))
        return perceive(camera, scene.bed, cfg, seed=seed, views=views, progress=progress,
                        ready_diameter_m=ready_diameter_m)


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
