"""TSDF fusion with Open3D: VGN's 40^3 grid over a 30 cm cube, a finer volume for the point cloud.

VGN's volume (Breyer et al. 2020) is a cube of ``vgn_size_m`` centred on the bed in x and y whose
bottom lies ``vgn_floor_m`` below the casing (VGN's table sits at finger depth above the cube's
floor). Its grid is saved in VGN's convention: ``grid[i, j, k]`` is the voxel at index (x, y, z),
value ``(tsdf + 1) / 2`` in (0, 1) near surfaces (0.5 on the surface) and 0 where unobserved or
beyond the truncation band, the values Open3D's ``extract_voxel_grid`` gives VGN.

The fine volume (``voxel_m``) gives the point cloud with normals that the pose estimation works on,
and with colours where every frame has a colour image (an RGB-D camera): the volume then carries a
colour per voxel, Open3D's weighted running mean of the pixels that saw it (Curless & Levoy
1996's averaging applied to colour, as in Newcombe et al. 2011's KinectFusion); depth alone fuses
exactly as without.
It is Open3D's sparse ``VoxelBlockGrid`` (the tensor successor of ``ScalableTSDFVolume``, whose
legacy implementation integrates nothing in the 0.20 wheel: every extraction comes back empty).
Depth pixels whose points fall outside the bed (plus a margin) are not integrated: the casing
around it only costs time. The fused region is a ``Bed`` (``bed_box``) or any axis-aligned box of
the world frame (``detect`` passes the region its recording covers, in a bed frame it found from
the data); VGN's cube can sit anywhere (``vgn_origin_m``), and ``vgn_from_points`` builds the same
grid from a point cloud when there are no depth images.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c
from scipy import ndimage

from ..scene import Bed
from . import FusionConfig
from .camera import DepthFrame

BED_MARGIN_M = 0.01   # fused region beyond the bed's edge (m)
MAX_HEIGHT_M = 0.15   # fused region above the casing (m)


@dataclass(frozen=True)
class VgnGrid:
    """VGN's TSDF grid and where it is: voxel (i, j, k) spans ``origin + voxel_m * [i, i+1) ...``."""

    grid: np.ndarray        # (R, R, R) float32
    origin: np.ndarray      # (3,) world position of the cube's lower corner (m)
    voxel_m: float

    def save(self, path: str) -> None:
        np.save(path, self.grid)


@dataclass(frozen=True)
class Fusion:
    """What fusion hands on: the fused point cloud (world frame) with normals, and VGN's grid."""

    points: np.ndarray      # (N, 3)
    normals: np.ndarray     # (N, 3), unit, pointing out of the surface
    vgn: VgnGrid
    colors: np.ndarray | None = None   # (N, 3) RGB in [0, 1], where the frames had colour

    def point_cloud(self) -> o3d.geometry.PointCloud:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        pc.normals = o3d.utility.Vector3dVector(self.normals)
        if self.colors is not None:
            pc.colors = o3d.utility.Vector3dVector(self.colors)
        return pc


def bed_box(bed: Bed, margin_m: float = BED_MARGIN_M, height_m: float = MAX_HEIGHT_M) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper corners of the region above the bed that is fused (world frame)."""
    sx, sy = bed.size[0] / 2.0 + margin_m, bed.size[1] / 2.0 + margin_m
    return (np.array([-sx, -sy, bed.casing_height - 0.02]), np.array([sx, sy, bed.casing_height + height_m]))


Box = tuple[np.ndarray, np.ndarray]   # lower and upper corners of an axis-aligned box (m)


def vgn_origin(bed: Bed, cfg: FusionConfig, centre_xy_m: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
    """Lower corner of VGN's cube: centred on ``centre_xy_m`` (default the bed's centre), the casing
    ``vgn_floor_m`` above its floor."""
    half = cfg.vgn_size_m / 2.0
    return np.array([centre_xy_m[0] - half, centre_xy_m[1] - half, bed.casing_height - cfg.vgn_floor_m])


def _as_box(region: Bed | Box) -> Box:
    if isinstance(region, Bed):
        return bed_box(region)
    lo, hi = (np.asarray(v, dtype=float) for v in region)
    return lo, hi


def masked_depth(frame: DepthFrame, pose: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """The frame's depth with pixels whose world points (through ``pose``) leave ``box`` set to 0."""
    k = frame.intrinsics
    z = frame.depth_m
    rx = ((np.arange(k.width, dtype=np.float32) - k.cx) / k.fx)[None, :]
    ry = ((np.arange(k.height, dtype=np.float32) - k.cy) / k.fy)[:, None]
    rot, t = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
    keep = z > 0
    for axis in range(3):   # world coordinate = (R @ [rx z, ry z, z])[axis] + t[axis]
        w = (rot[axis, 0] * rx + rot[axis, 1] * ry + rot[axis, 2]) * z + t[axis]
        keep &= (w >= box[0][axis]) & (w <= box[1][axis])
    return np.where(keep, z, np.float32(0.0))


def _rgbd(depth_m: np.ndarray) -> o3d.geometry.RGBDImage:
    color = o3d.geometry.Image(np.zeros((*depth_m.shape, 3), dtype=np.uint8))
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        color, o3d.geometry.Image(np.ascontiguousarray(depth_m, dtype=np.float32)), depth_scale=1.0,
        depth_trunc=1e3, convert_rgb_to_intensity=False)


def _o3d_intrinsics(frame: DepthFrame) -> o3d.camera.PinholeCameraIntrinsic:
    k = frame.intrinsics
    return o3d.camera.PinholeCameraIntrinsic(k.width, k.height, k.fx, k.fy, k.cx, k.cy)


def vgn_grid(volume: o3d.pipelines.integration.UniformTSDFVolume, resolution: int) -> np.ndarray:
    """VGN's grid from Open3D's volume: ``(tsdf + 1) / 2`` where observed and |tsdf| < 0.98
    (Open3D's ``extract_voxel_grid`` rule), else 0; index order (x, y, z)."""
    values = np.asarray(volume.extract_volume_tsdf()).reshape(resolution, resolution, resolution, 2)
    tsdf, weight = values[..., 0], values[..., 1]
    keep = (weight > 0) & (tsdf < 0.98) & (tsdf >= -0.98)
    return np.where(keep, (tsdf + 1.0) * 0.5, 0.0).astype(np.float32)


def _block_count(box: Box, voxel_m: float, block_resolution: int = 16) -> int:
    """Room for the blocks a bed's surfaces touch: a few layers over the fused area (the hash map
    grows if that is too few)."""
    block = voxel_m * block_resolution
    lo, hi = box
    return int(8 * np.prod(np.ceil((hi[:2] - lo[:2]) / block))) + 256


def _coarse_volume(origin: np.ndarray, cfg: FusionConfig) -> o3d.pipelines.integration.UniformTSDFVolume:
    vgn_voxel = cfg.vgn_size_m / cfg.vgn_resolution
    return o3d.pipelines.integration.UniformTSDFVolume(
        length=cfg.vgn_size_m, resolution=cfg.vgn_resolution, sdf_trunc=cfg.vgn_trunc_voxels * vgn_voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor, origin=np.asarray(origin).reshape(3, 1))


def vgn_from_frames(frames: Sequence[DepthFrame], poses: Sequence[np.ndarray], origin: np.ndarray,
                    cfg: FusionConfig) -> VgnGrid:
    """VGN's grid of the cube at ``origin`` (lower corner, world frame) from depth frames."""
    coarse = _coarse_volume(origin, cfg)
    for frame, pose in zip(frames, poses, strict=True):
        coarse.integrate(_rgbd(frame.depth_m), _o3d_intrinsics(frame), np.linalg.inv(pose))
    return VgnGrid(vgn_grid(coarse, cfg.vgn_resolution), np.asarray(origin, dtype=float),
                   cfg.vgn_size_m / cfg.vgn_resolution)


def fuse(frames: Sequence[DepthFrame], poses: Sequence[np.ndarray], bed: Bed | Box, cfg: FusionConfig,
         vgn_origin_m: np.ndarray | None = None) -> Fusion:
    """Integrate every frame at its (refined) pose into both volumes; extract the point cloud.

    ``bed``: a ``Bed`` (the region ``bed_box`` of it) or a box (lo, hi) of the world frame.
    ``vgn_origin_m``: the lower corner of VGN's cube; default ``vgn_origin`` of the bed, or for a
    box the cube centred on it in x and y with the casing (z = 0) ``vgn_floor_m`` above its floor."""
    box = _as_box(bed)
    device = o3c.Device("CPU:0")
    colour = bool(frames) and all(f.color is not None for f in frames)
    names, dtypes, channels = ("tsdf", "weight"), (o3c.float32, o3c.float32), ((1), (1))
    if colour:
        names, dtypes, channels = (*names, "color"), (*dtypes, o3c.float32), (*channels, 3)
    fine = o3d.t.geometry.VoxelBlockGrid(
        attr_names=names, attr_dtypes=dtypes, attr_channels=channels,
        voxel_size=cfg.voxel_m, block_resolution=16, block_count=_block_count(box, cfg.voxel_m), device=device)
    if vgn_origin_m is not None:
        origin = np.asarray(vgn_origin_m, dtype=float)
    elif isinstance(bed, Bed):
        origin = vgn_origin(bed, cfg)
    else:
        origin = vgn_origin(Bed(), cfg, 0.5 * (box[0][:2] + box[1][:2]))
    vgn_voxel = cfg.vgn_size_m / cfg.vgn_resolution
    coarse = _coarse_volume(origin, cfg)
    for frame, pose in zip(frames, poses, strict=True):
        extrinsic = np.linalg.inv(pose)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(masked_depth(frame, pose, box))))
        K = o3c.Tensor(frame.intrinsics.K, o3c.float64)
        ext = o3c.Tensor(extrinsic, o3c.float64)
        far = float(frame.depth_m.max()) + 0.1
        blocks = fine.compute_unique_block_coordinates(depth, K, ext, depth_scale=1.0, depth_max=far,
                                                       trunc_voxel_multiplier=cfg.trunc_voxels)
        if colour:
            # Open3D takes float colours with float depth (uint8 only with uint16 depth)
            rgb = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.color, dtype=np.float32) / 255.0))
            fine.integrate(blocks, depth, rgb, K, ext, depth_scale=1.0, depth_max=far,
                           trunc_voxel_multiplier=cfg.trunc_voxels)
        else:
            fine.integrate(blocks, depth, K, ext, depth_scale=1.0, depth_max=far,
                           trunc_voxel_multiplier=cfg.trunc_voxels)
        coarse.integrate(_rgbd(frame.depth_m), _o3d_intrinsics(frame), extrinsic)
    # Open3D keeps voxels whose weight (views that saw them) is strictly above the threshold.
    threshold = min(cfg.min_views, len(frames)) - 0.5
    try:
        cloud = fine.extract_point_cloud(weight_threshold=threshold)
        points = cloud.point.positions.numpy().astype(float)
        normals = cloud.point.normals.numpy().astype(float)
        colors = cloud.point.colors.numpy().astype(float) if colour else None
    except RuntimeError:  # Open3D raises on an empty extraction (nothing was seen)
        points, normals = np.zeros((0, 3)), np.zeros((0, 3))
        colors = np.zeros((0, 3)) if colour else None
    inside = np.all((points >= box[0]) & (points <= box[1]), axis=1)
    points, normals = points[inside], normals[inside]
    order = np.lexsort(points.T[::-1])   # Open3D's hash map returns blocks in a thread-dependent order
    if colors is not None:
        colors = np.clip(colors[inside][order], 0.0, 1.0)
    return Fusion(points[order], normals[order], VgnGrid(vgn_grid(coarse, cfg.vgn_resolution), origin, vgn_voxel),
                  colors)


def vgn_from_points(points: np.ndarray, origin: np.ndarray, cfg: FusionConfig, cell_m: float = 0.0015) -> VgnGrid:
    """VGN's grid of the cube at ``origin`` from a point cloud (world frame, z up), when there are no
    depth images to integrate.

    Each voxel centre's value is ``(clip(s d / trunc, -1, 1) + 1) / 2`` with ``d`` its distance to the
    nearest point and ``s`` its side of the visible surface: -1 below the highest point of its column
    (a ``cell_m`` height map, so under a cap is inside, as a camera above would fuse it), +1 above;
    0 (unobserved) farther than the truncation distance, and |tsdf| >= 0.98 is dropped as Open3D's
    ``extract_voxel_grid`` does. No normals are needed, so their orientation cannot flip a sign."""
    from scipy.spatial import cKDTree

    res = cfg.vgn_resolution
    voxel = cfg.vgn_size_m / res
    trunc = cfg.vgn_trunc_voxels * voxel
    origin = np.asarray(origin, dtype=float)
    grid = np.zeros((res, res, res), dtype=np.float32)
    lo, hi = origin - trunc, origin + cfg.vgn_size_m + trunc
    pts = points[np.all((points >= lo) & (points <= hi), axis=1)]
    if len(pts) == 0:
        return VgnGrid(grid, origin, voxel)
    centres = origin + voxel * (np.stack(np.meshgrid(*(np.arange(res),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)
                                + 0.5)
    d, _ = cKDTree(pts).query(centres, distance_upper_bound=trunc)
    near = np.isfinite(d)
    # Column heights: the highest point per cell, empty cells filled from their neighbours.
    n_cells = int(np.ceil((cfg.vgn_size_m + 2 * trunc) / cell_m)) + 1
    ij = np.clip(np.floor((pts[:, :2] - lo[:2]) / cell_m).astype(int), 0, n_cells - 1)
    top = np.full((n_cells, n_cells), -np.inf)
    np.maximum.at(top, (ij[:, 0], ij[:, 1]), pts[:, 2])
    for _ in range(3):
        top = np.where(np.isfinite(top), top, ndimage.maximum_filter(top, size=3))
    cij = np.clip(np.floor((centres[near, :2] - lo[:2]) / cell_m).astype(int), 0, n_cells - 1)
    column = top[cij[:, 0], cij[:, 1]]
    sign = np.where(centres[near, 2] > column, 1.0, -1.0)
    tsdf = np.clip(sign * d[near] / trunc, -1.0, 1.0)
    values = np.zeros(len(centres))
    keep = np.abs(tsdf) < 0.98
    values[np.flatnonzero(near)[keep]] = (tsdf[keep] + 1.0) * 0.5
    return VgnGrid(values.reshape(res, res, res).astype(np.float32), origin, voxel)
