"""Recorded data from the simulator, for ``detect``'s tests and benchmark: a generated bed rendered
by the simulated depth camera (noise model and kinematic pose errors as in ``scan``), moved into a
random frame, written as a recording folder or a point-cloud file.

Beds wider than VGN's 30 cm cube are surveyed from arcs round several targets (a grid of them,
``survey_poses``), as one would move a wrist camera over a large bed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation

from ..scene import Bed, MushroomSpec, Scene
from . import PerceptionConfig, ScanConfig
from .camera import DepthFrame
from .scan import look_at

SURVEY_CELL_M = 0.30   # one arc of views per cell of this size


def survey_poses(cfg: ScanConfig, bed: Bed, views: int | None = None) -> list[np.ndarray]:
    """Camera poses (T_world_camera) over a bed: ``scan.arc_poses`` for a bed that fits one
    ``SURVEY_CELL_M`` cell; for a larger one, arcs round the centre of each cell of an n x m grid,
    ``views`` poses in all (at least 3 a cell), the arcs' azimuths staggered so that together they
    look from every side."""
    from .scan import arc_poses

    n = cfg.views if views is None else views
    nx, ny = (max(1, math.ceil(s / SURVEY_CELL_M - 1e-9)) for s in bed.size)
    if nx * ny == 1:
        return arc_poses(cfg, bed, n)
    cells = [(i, j) for i in range(nx) for j in range(ny)]
    per = max(3, math.ceil(n / len(cells)))
    theta = math.radians(cfg.polar_deg)
    poses = []
    for c, (i, j) in enumerate(cells):
        target = np.array([(i + 0.5) * bed.size[0] / nx - bed.size[0] / 2.0,
                           (j + 0.5) * bed.size[1] / ny - bed.size[1] / 2.0, bed.casing_height + cfg.target_height_m])
        for k in range(per):
            phi = 2.0 * math.pi * (k + c / len(cells)) / per
            direction = np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)])
            poses.append(look_at(target + cfg.radius_m * direction, target,
                                 fallback_right=(-math.sin(phi), math.cos(phi), 0.0)))
    return poses


def record_scene(scene: Scene, cfg: PerceptionConfig | None = None, seed: int = 0,
                 views: int | None = None) -> list[DepthFrame]:
    """Depth frames of a bed from ``survey_poses``, with the camera noise and the kinematic pose
    errors (each frame carries the pose the robot reports, in the world frame)."""
    from ..sim.world import BedSim
    from .camera import SimulatedDepthCamera
    from .scan import PoseErrorModel, capture_scan

    cfg = cfg or PerceptionConfig()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    poses = survey_poses(cfg.scan, scene.bed, views)
    errors = PoseErrorModel(cfg.scan.pose_sigma_m, cfg.scan.pose_sigma_deg)
    with BedSim(scene) as sim:
        camera = SimulatedDepthCamera(sim, cfg, seed=np.random.SeedSequence([seed, 0]))
        return capture_scan(camera, poses, errors, rng)


def random_rigid(rng: np.random.Generator, max_translation_m: float = 1.0) -> np.ndarray:
    """A uniformly random rotation and a translation uniform in a cube of ``max_translation_m``."""
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    t[:3, 3] = rng.uniform(-max_translation_m, max_translation_m, 3)
    return t


def moved_frames(frames: Sequence[DepthFrame], t_input_world: np.ndarray) -> list[DepthFrame]:
    """The frames with their poses in the input frame: ``T_input_camera = T_input_world @ T_world_camera``."""
    return [replace(f, pose=t_input_world @ f.pose,
                    true_pose=None if f.true_pose is None else t_input_world @ f.true_pose) for f in frames]


def raw_cloud(frames: Sequence[DepthFrame], stride: int = 1, registered: bool = False) -> np.ndarray:
    """Every valid pixel of every frame, back-projected through its pose: an unfused multi-view
    cloud, noise, overlaps and all (metres, the poses' frame). ``registered``: through the true
    poses (a registration that left no error); else the reported ones, pose errors included."""
    return np.vstack([f.points_world(stride, pose=f.true_pose if registered else None) for f in frames])


def segmented_cloud(frames: Sequence[DepthFrame], stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The registered raw cloud (world frame) and the body id each point shows (simulation only:
    the casing is the body seen most; mushroom k of the scene is the casing's id + 1 + k)."""
    pts, ids = [], []
    for f in frames:
        pts.append(f.points_world(stride, pose=f.true_pose))
        z = f.depth_m[::stride, ::stride]
        ids.append(f.segmentation[::stride, ::stride][z > 0])
    return np.vstack(pts), np.concatenate(ids)


def moved_spec(m: MushroomSpec, t: np.ndarray) -> MushroomSpec:
    """A mushroom moved by the rigid transform ``t`` (for checks in another frame)."""
    rot = Rotation.from_matrix(t[:3, :3])
    pos = t[:3, :3] @ np.asarray(m.position) + t[:3, 3]
    quat = (rot * Rotation.from_quat(m.orientation)).as_quat()
    return replace(m, position=tuple(float(v) for v in pos), orientation=tuple(float(v) for v in quat))
