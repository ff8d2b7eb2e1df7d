"""The scan: camera poses over the bed, the robot's error in knowing them, and ICP refinement.

Poses: N views on an arc (VGN's set-up: the camera on a sphere around the workspace centre at 30 deg
from vertical, looking at the centre). Each pose is ``T_world_camera`` in the OpenCV optical frame.

Pose error: the camera rides on the arm, and forward kinematics with joint-encoder and kinematic-
model errors (and a hand-eye calibration) gives its pose only to about a millimetre and a few
tenths of a degree. Views far apart in joint space have nearly independent errors, so the model
is one independent rigid error per view in the camera frame: ``T_true = T_reported @ E``, with
``E`` a rotation vector and a translation drawn from zero-mean Gaussians (``ScanConfig``).

Refinement (Open3D ICP, point-to-plane by default): each view's cloud is registered to the model
made of the others, twice round; since ICP fixes only the views' poses relative to each other, the
common rigid offset that remains free is set so that the corrections average to zero, the best
estimate when every view's error has zero mean.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from ..scene import Bed
from . import ScanConfig
from .camera import Camera, DepthFrame


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0),
            fallback_right: Sequence[float] = (1.0, 0.0, 0.0)) -> np.ndarray:
    """``T_world_camera`` of an OpenCV camera at ``eye`` looking at ``target``, image "down" toward
    ``-up``. ``fallback_right`` is the image x axis when the view is along ``up``."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(-up, z)
    if np.linalg.norm(x) < 1e-9:
        x = np.asarray(fallback_right, dtype=float) - np.dot(fallback_right, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, y, z])
    pose[:3, 3] = eye
    return pose


def arc_poses(cfg: ScanConfig, bed: Bed, views: int | None = None) -> list[np.ndarray]:
    """``views`` camera poses on an arc around the bed centre, ``cfg.polar_deg`` from vertical at
    ``cfg.radius_m``. ``arc_deg = 360``: evenly round the bed; less: an arc centred on +x."""
    n = cfg.views if views is None else views
    theta = math.radians(cfg.polar_deg)
    target = np.array([0.0, 0.0, bed.casing_height + cfg.target_height_m])
    if cfg.arc_deg >= 360.0:
        phis = [2.0 * math.pi * k / n for k in range(n)]
    else:
        span = math.radians(cfg.arc_deg)
        phis = [0.0] if n == 1 else [span * (k / (n - 1) - 0.5) for k in range(n)]
    poses = []
    for phi in phis:
        direction = np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)])
        right = (-math.sin(phi), math.cos(phi), 0.0)
        poses.append(look_at(target + cfg.radius_m * direction, target, fallback_right=right))
    return poses


def hides_bed(points: np.ndarray, radius_m: float, poses: Sequence[np.ndarray], bed: Bed,
              height_m: float = 0.08) -> list[int]:
    """The views (indices into ``poses``) in which something at ``points`` (n, 3) (e.g. the arm's link
    origins, each the centre of a ball of ``radius_m``) stands between the camera and the bed: the
    ray from the camera through the point meets the casing plane within the tray's footprint
    (widened by the ball's shadow there), and the point is above the casing and nearer than it.
    ``height_m`` counts the tallest mushroom in: a ball that low next to the tray hides caps too."""
    pts = np.asarray(points, dtype=float)
    half = np.array(bed.size) / 2.0
    z_bed = bed.casing_height
    hidden = []
    for i, pose in enumerate(poses):
        c = np.asarray(pose)[:3, 3]
        d = pts - c
        depth = np.linalg.norm(d, axis=1)
        below = d[:, 2] < -1e-9                          # the ray goes down, towards the casing
        s = np.where(below, (z_bed - c[2]) / np.where(below, d[:, 2], -1.0), 0.0)
        hit = c + s[:, None] * d
        shadow = radius_m * s                            # the ball's radius, scaled to the plane
        inside = (np.abs(hit[:, :2]) <= half + shadow[:, None]).all(axis=1)
        in_front = (s > 1.0) & (pts[:, 2] > z_bed - radius_m) & (depth > 0)
        low = pts[:, 2] < z_bed + height_m + radius_m
        near = (np.abs(pts[:, :2]) <= half + radius_m).all(axis=1) & low   # in the bed's own space
        if (below & inside & in_front).any() or near.any():
            hidden.append(i)
    return hidden


def rigid(rotvec: Sequence[float], translation: Sequence[float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    t[:3, 3] = translation
    return t


@dataclass(frozen=True)
class PoseErrorModel:
    """Independent per-view camera pose error, in the camera frame: ``T_true = T_reported @ E``."""

    sigma_m: float
    sigma_deg: float

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """One error transform E."""
        return rigid(rng.normal(0.0, math.radians(self.sigma_deg), 3), rng.normal(0.0, self.sigma_m, 3))


def capture_scan(camera: Camera, reported: Sequence[np.ndarray], errors: PoseErrorModel | None,
                 rng: np.random.Generator) -> list[DepthFrame]:
    """Take one frame per pose. The robot believes it is at ``reported[k]``; with an error model the
    camera really is at ``reported[k] @ E_k``. Each frame carries the reported pose."""
    frames = []
    for pose in reported:
        true = pose @ errors.sample(rng) if errors is not None else np.asarray(pose, dtype=float)
        frame = camera.capture(true)
        frames.append(replace(frame, pose=np.asarray(pose, dtype=float).copy(), true_pose=true))
    return frames


# ----------------------------------------------------------------------------- ICP

def _cloud(points: np.ndarray, voxel_m: float, camera_centre: np.ndarray) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc = pc.voxel_down_sample(voxel_m)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4.0 * voxel_m, max_nn=30))
    pc.orient_normals_towards_camera_location(camera_centre)
    return pc


def _merge(clouds: Sequence[o3d.geometry.PointCloud], voxel_m: float) -> o3d.geometry.PointCloud:
    out = o3d.geometry.PointCloud()
    for c in clouds:
        out += c
    return out.voxel_down_sample(voxel_m)


def _average_correction(corrections: Sequence[np.ndarray]) -> np.ndarray:
    """The rigid transform whose rotation vector and translation are the mean of the
    corrections' (first-order mean on SE(3); the corrections are small)."""
    rv = np.mean([Rotation.from_matrix(c[:3, :3]).as_rotvec() for c in corrections], axis=0)
    tr = np.mean([c[:3, 3] for c in corrections], axis=0)
    return rigid(rv, tr)


@contextmanager
def one_thread() -> Iterator[None]:
    """Open3D on one thread inside. Its ICP sums the correspondences' terms over threads in the
    order they finish, so the same frames gave poses that differ in the last bit from run to run
    (2.2e-16), and a harvest run, whose later steps amplify any difference, did not repeat itself
    with the same seed (two runs of one rough bed parted at its eighth pick). ``perceive`` runs
    every stage so: on this machine's 2 cores a rough bed's scan then takes 0.2 s longer (the
    fusion; the ICP's time did not change)."""
    n = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(n)


def refine_poses(frames: Sequence[DepthFrame], cfg: ScanConfig, crop: tuple[np.ndarray, np.ndarray] | None = None,
                 passes: int = 2) -> list[np.ndarray]:
    """ICP-refined ``T_world_camera`` of every frame (the frames' own poses are the start).

    ``crop`` (lo, hi corners, world) limits the clouds to the bed. Each pass registers every view
    to the merged cloud of all other views at their current estimates; the gauge left free by
    relative registration is fixed by making the mean correction zero."""
    poses = [np.asarray(f.pose, dtype=float).copy() for f in frames]
    if cfg.icp == "off" or len(frames) < 2:
        return poses
    estimation = (o3d.pipelines.registration.TransformationEstimationPointToPlane() if cfg.icp == "point-to-plane"
                  else o3d.pipelines.registration.TransformationEstimationPointToPoint())
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(
        relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=cfg.icp_iterations)
    local = []
    for f in frames:
        p = f.points_camera(stride=1)
        if crop is not None:
            w = p @ f.pose[:3, :3].T + f.pose[:3, 3]
            lo, hi = crop
            p = p[np.all((w >= lo) & (w <= hi), axis=1)]
        local.append(_cloud(p, cfg.icp_voxel_m, np.zeros(3)))   # in the camera frame
    with one_thread():   # the same frames, the same poses (one_thread)
        for _ in range(passes):
            world = [o3d.geometry.PointCloud(c).transform(t) for c, t in zip(local, poses, strict=True)]
            for k in range(len(frames)):
                target = _merge([w for j, w in enumerate(world) if j != k], cfg.icp_voxel_m)
                for dist in (2.0 * cfg.icp_max_distance_m, cfg.icp_max_distance_m):
                    result = o3d.pipelines.registration.registration_icp(
                        local[k], target, dist, poses[k], estimation, criteria)
                    poses[k] = np.asarray(result.transformation)
                world[k] = o3d.geometry.PointCloud(local[k]).transform(poses[k])
    corrections = [p @ np.linalg.inv(f.pose) for p, f in zip(poses, frames, strict=True)]
    gauge = np.linalg.inv(_average_correction(corrections))
    return [gauge @ p for p in poses]


def pose_error(estimate: np.ndarray, truth: np.ndarray, at: np.ndarray | None = None) -> tuple[float, float]:
    """Rotation (deg) and translation (m) of ``estimate`` relative to ``truth``; with ``at`` (a world
    point), the translation is the displacement of that point instead (what matters at the bed)."""
    delta = estimate @ np.linalg.inv(truth)
    angle = math.degrees(np.linalg.norm(Rotation.from_matrix(delta[:3, :3]).as_rotvec()))
    if at is None:
        return angle, float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))
    return angle, float(np.linalg.norm(delta[:3, :3] @ at + delta[:3, 3] - at))
