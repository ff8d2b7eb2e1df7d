"""``mushroom-harvest detect INPUT --out DIR``: perception on a user's own recorded data.

INPUT is a point-cloud file, a recording folder or a ROS bag; nothing is simulated.

**Point cloud** (``.ply`` or ``.pcd``, with or without normals and colours, any frame, metres or
millimetres: ``--units m|mm``; colours are kept, a voxel's averaged, and used as a cue). It is
downsampled to one point per ``detect.voxel_m`` voxel (1.5 mm, the fine TSDF's voxel; Open3D
``voxel_down_sample``, which averages the points of a voxel), points with fewer than
``outlier_min_neighbours`` neighbours within ``outlier_radius_m`` are dropped as outliers, and
the rest goes to estimation.

**Recording folder**: depth images with the camera's intrinsics and one pose per image::

    FOLDER/recording.yaml     # or recording.json
    FOLDER/depth/000000.png   # 16-bit PNG, counts of depth_unit_m (1 mm), 0 = no reading
    FOLDER/depth/000001.npy   # or float32 .npy in metres

    # recording.yaml
    intrinsics: {width: 848, height: 480, fx: 425.0, fy: 425.0, cx: 423.5, cy: 239.5}
    depth_unit_m: 0.001                   # metres per PNG count (optional; default 0.001)
    frames:                               # one pose per depth image
      - depth: depth/000000.png
        pose: [[1, 0, 0, 0.1], [0, -1, 0, 0], [0, 0, -1, 0.45], [0, 0, 0, 1]]   # T_input_camera
      - depth: depth/000001.npy
        pose: {position: [0.1, 0, 0.45], orientation: [1, 0, 0, 0]}            # quaternion x y z w

The camera frame is OpenCV's optical frame (x right, y down, z along the view); pose translations
are in ``--units``. A RealSense recording comes in as Open3D exports it
(``o3d.t.io.RSBagReader`` ``save_frames`` writes ``depth/*.png`` and ``intrinsic.json``):
``intrinsics: intrinsic.json`` reads Open3D's file, depth scale included; or copy the stream's
``rs2_intrinsics`` (``width, height, fx, fy, ppx, ppy``) and the sensor's depth scale
(``depth_unit_m``). The poses are the robot's (forward kinematics times the hand-eye
calibration). ``inputs.py`` reads and checks it all; ``inputs.write_recording`` writes it.
The frames then take ``scan``'s path: Open3D ICP refines the poses (it takes out errors of a few
centimetres), a TSDF fuses them (``fusion.fuse``) over the region the recording covers. A frame
whose points over the casing agree with the other views (within ``AGREE_M``) less than half as
often as the median view's is refused by name: its pose is not where its image was taken.

**ROS bag** (``rosbag.py``; ROS 1 ``.bag``, ROS 2 folder with ``metadata.yaml``, ``.db3`` or
``.mcap``): a ``sensor_msgs/msg/PointCloud2`` topic gives its last message as a point cloud, in the
message's frame; a depth ``sensor_msgs/msg/Image`` topic (16UC1 mm, 32FC1 m) with its
``CameraInfo`` and the camera's TF (``--tf-topic``, default /tf, and /tf_static) gives a recording,
each image posed by the TF chain from its tree's root to the image's frame at the nearest samples,
``--max-frames`` images (default 30) evenly spaced over the topic. ``--topic`` and
``--info-topic`` choose where the bag has several candidates; a missing or ambiguous topic is a
one-line error listing the bag's topics.

**All**: the casing plane (RANSAC) and the side the caps stand on are found from the data
(``bedframe.py``), the points are moved into that bed frame (casing plane z = 0, z up), heights
are measured from a grid of casing heights (an uneven casing; where the casing leaves its band, a
rough one, the local surface of ``ground.py``), and ``estimate.py`` finds every mushroom. VGN's
30 cm TSDF cube is placed over the *best region for grasping*: the position whose cube holds the
most detections (by summed confidence) wholly inside it.

Outputs in DIR:

- ``detections.json``: ``mushrooms`` (the input frame, in metres: the input's axes and origin,
  a millimetre input's coordinates x 0.001), each ``{apex, axis, cap_diameter, score, ready}`` as ``scan``
  writes them plus ``id``, its number in the picture; ``bed_frame`` with ``T_input_bed`` (4x4, metres,
  ``p_input = T_input_bed p_bed``) and the same detections in the bed frame; the casing plane in
  the input frame; what was done and what it cost (points read and used, voxel, times, peak memory);
- ``detections.png``: top and side views of the cloud (bed frame) with every detection numbered,
  its cap circle and its axis;
- ``tsdf.npy`` (VGN's grid, ``fusion.py``'s convention) and ``tsdf.json`` (its origin and voxel in
  the bed frame, ``T_input_bed``, and which detections lie inside);
- ``cloud.ply``: the cloud estimation saw, bed frame, with normals;
- ``metrics.json`` with ``--truth bed.yaml``: ``metrics.evaluate`` against the bed file's
  mushrooms. The bed file is in its own frame; ``--truth-transform T.yaml`` gives ``T_input_truth``
  (a 4x4 matrix, translation in ``--units``; default identity). The detections are compared in
  the truth's frame, mapped there from the input frame by the inverse of that rigid transform,
  which leaves every distance and angle as it is in the input frame.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
import numpy as np

from ..config import ConfigError, load_config, read_yaml
from ..scene import Bed, Scene, load_scene
from . import PerceptionConfig

if TYPE_CHECKING:  # the stage modules load Open3D and PyBullet: imported where a detection runs
    from .bedframe import BedFrame
    from .camera import DepthFrame
    from .estimate import Detection
    from .fusion import Fusion
    from .inputs import Cloud, Recording

PREVIEW_STRIDE = 4          # pixel stride of the preliminary cloud a recording's bed frame comes from
AGREE_M = 0.002             # a view's point agrees with the others within this (m)
REGION_STEP_M = 0.005       # grid step of the search for the best VGN region (m)
REGION_MARGIN_M = 0.005     # a detection is inside the VGN cube when its cap is this far inside (m)


@dataclass
class DetectResult:
    """What ``detect`` gives: detections in the bed frame and in the input frame (metres), the bed
    frame, the data estimation saw (``fusion``, bed frame: points, normals and VGN's grid over the
    best region), counts, and the wall-clock and CPU time of each stage (s)."""

    kind: str                                   # "cloud" or "recording"
    detections: list[Detection]                 # bed frame
    detections_input: list[Detection]           # input frame
    frame: BedFrame
    fusion: Fusion
    n_read: int                                 # points read (cloud) or valid depth pixels (recording)
    n_used: int                                 # points estimation saw
    n_outliers: int = 0
    region_members: list[int] = field(default_factory=list)   # detections inside VGN's cube
    frames: list[DepthFrame] = field(default_factory=list)     # recordings: bed-frame poses, refined
    times_s: dict[str, float] = field(default_factory=dict)
    cpu_s: dict[str, float] = field(default_factory=dict)

    @property
    def total_s(self) -> float:
        return float(sum(self.times_s.values()))


class _Clock:
    def __init__(self, note: Callable[[str], None] | None) -> None:
        self.times: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.note = note or (lambda _stage: None)
        self._start = (time.perf_counter(), time.process_time())

    def lap(self, stage: str) -> None:
        now = (time.perf_counter(), time.process_time())
        self.times[stage] = self.times.get(stage, 0.0) + now[0] - self._start[0]
        self.cpu[stage] = self.cpu.get(stage, 0.0) + now[1] - self._start[1]
        self._start = now
        self.note(stage)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MiB; Linux reports ``ru_maxrss`` in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----------------------------------------------------------------------------- shared steps

def neighbour_counts(points: np.ndarray, cell_m: float) -> np.ndarray:
    """For each point, how many other points lie in its cell or the 26 around it (cells of
    ``cell_m``): a cheap upper bound of the count within ``cell_m`` that is at least the count within
    it, so an isolated point is isolated by either. Batched over the occupied cells (a sorted key
    and 27 ``searchsorted`` lookups), where a KD-tree radius search on a million points takes tens
    of seconds."""
    ijk = np.floor(points / cell_m).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 3
    key = ((ijk[:, 0] + 1) * dims[1] + ijk[:, 1] + 1) * dims[2] + ijk[:, 2] + 1
    cells, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    total = np.zeros(len(cells), dtype=np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                other = cells + (dx * dims[1] + dy) * dims[2] + dz
                pos = np.clip(np.searchsorted(cells, other), 0, len(cells) - 1)
                total += np.where(cells[pos] == other, counts[pos], 0)
    return total[inverse] - 1


def clean_cloud(points: np.ndarray, normals: np.ndarray | None, cfg: PerceptionConfig
                ) -> tuple[np.ndarray, np.ndarray | None, int]:
    """Voxel downsample (``detect.voxel_m``, Open3D; a voxel's points averaged) and outlier removal
    (fewer than ``outlier_min_neighbours`` points in the 3 x 3 x 3 cells of ``outlier_radius_m``
    around a point's own); returns the points, their normals (averaged, when given) and how many
    outliers were dropped."""
    pts, nrm, _, n_out = clean_coloured_cloud(points, normals, None, cfg)
    return pts, nrm, n_out


def clean_coloured_cloud(points: np.ndarray, normals: np.ndarray | None, colors: np.ndarray | None,
                         cfg: PerceptionConfig) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, int]:
    """``clean_cloud`` keeping the colours too (a voxel's averaged, as its points)."""
    import open3d as o3d

    d = cfg.detect
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(normals)
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(colors)
    pc = pc.voxel_down_sample(d.voxel_m)
    pts = np.asarray(pc.points, dtype=float)
    nrm = np.asarray(pc.normals, dtype=float) if pc.has_normals() else None
    col = np.asarray(pc.colors, dtype=float) if pc.has_colors() else None
    if d.outlier_min_neighbours == 0 or not len(pts):
        return pts, nrm, col, 0
    keep = neighbour_counts(pts, max(d.outlier_radius_m, 2.0 * d.voxel_m)) >= d.outlier_min_neighbours
    return (pts[keep], None if nrm is None else nrm[keep], None if col is None else col[keep],
            int(np.count_nonzero(~keep)))


NORMAL_VOXEL_M = 0.003     # normals are estimated on a cloud this coarse and handed to the points in it


def oriented_normals(points: np.ndarray, normals: np.ndarray | None, voxel_m: float) -> np.ndarray:
    """Unit normals in the bed frame, turned to the +z side. When the input had none, they are
    estimated (Open3D, 12 nearest neighbours) on a ``NORMAL_VOXEL_M`` downsample and each point
    takes its nearest's: the same surface, a quarter of the cost on a million points."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    if normals is not None:
        n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    else:
        coarse = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(
            max(NORMAL_VOXEL_M, voxel_m))
        coarse.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(12))
        cn = np.asarray(coarse.normals, dtype=float)
        _, idx = cKDTree(np.asarray(coarse.points)).query(points)
        n = cn[idx]
    return np.where((n[:, 2] < 0)[:, None], -n, n)


def best_region(detections: Sequence[Detection], lo_xy: np.ndarray, hi_xy: np.ndarray, size_m: float
                ) -> tuple[np.ndarray, list[int]]:
    """Centre (bed frame xy) of the VGN cube over the best region for grasping, and the indices
    of the detections inside it: the cube that holds the largest summed confidence of caps wholly
    inside it (``REGION_MARGIN_M``), the nearest such to the centre of those caps when several tie.
    A bed that fits in the cube gets the cube centred on it."""
    lo_xy, hi_xy = np.asarray(lo_xy, dtype=float), np.asarray(hi_xy, dtype=float)
    half = size_m / 2.0
    if not detections:
        return 0.5 * (lo_xy + hi_xy), []
    apex = np.array([d.apex[:2] for d in detections])
    reach = np.array([d.cap_diameter / 2.0 for d in detections]) + REGION_MARGIN_M
    score = np.array([d.score for d in detections])
    if np.all(hi_xy - lo_xy <= size_m):
        centre = 0.5 * (lo_xy + hi_xy)
    else:
        axes = [np.arange(min(lo_xy[a] + half, hi_xy[a] - half), max(lo_xy[a] + half, hi_xy[a] - half)
                          + REGION_STEP_M, REGION_STEP_M) if hi_xy[a] - lo_xy[a] > size_m
                else np.array([0.5 * (lo_xy[a] + hi_xy[a])]) for a in range(2)]
        cand = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
        inside = np.all(np.abs(apex[None, :, :] - cand[:, None, :]) <= half - reach[None, :, None], axis=2)
        total = inside @ score
        best = np.flatnonzero(total >= total.max() - 1e-9)
        members = inside[best]
        centroid = np.array([apex[m].mean(axis=0) if m.any() else cand[b] for b, m in zip(best, members, strict=True)])
        centre = cand[best[np.argmin(np.linalg.norm(cand[best] - centroid, axis=1))]]
    inside = np.all(np.abs(apex - centre) <= half - reach[:, None], axis=1)
    return centre, [int(i) for i in np.flatnonzero(inside)]


def _estimate(points_bed: np.ndarray, cfg: PerceptionConfig, seed: int, colors: np.ndarray | None = None,
              ready_diameter_m: float | None = None) -> list[Detection]:
    """Estimation in the bed frame: heights from ``fit_casing_surface`` (a casing uneven by a few
    mm), or where the casing leaves its band (``casing_band_m``: furrows and clumps of a rough bed)
    from the local surface of ``ground.py``; colours, where the cloud has them, as a cue."""
    from .bedframe import fit_casing_surface
    from .estimate import Plane, estimate_mushrooms, mark_ready
    from .ground import LocalCasing, casing_and_colours
    from .perceive import default_ready_diameter

    plane = Plane(np.array([0.0, 0.0, 1.0]), 0.0)       # the bed frame's casing plane
    local, like = casing_and_colours(points_bed, colors, plane, cfg.estimate)
    if isinstance(local, LocalCasing) and max(abs(v) for v in local.span_m) > cfg.detect.casing_band_m:
        casing = local
    else:
        casing = fit_casing_surface(points_bed, cfg.detect.casing_cell_m, cfg.detect.casing_band_m,
                                    cfg.estimate.plane_threshold_m, seed)
    dets = estimate_mushrooms(points_bed, cfg.estimate, seed=seed, casing=casing, cap_like=like)
    return mark_ready(dets, default_ready_diameter() if ready_diameter_m is None else ready_diameter_m)


def _finish(kind: str, frame: BedFrame, points_bed: np.ndarray, normals_bed: np.ndarray,
            detections: list[Detection], vgn_for: Callable[[np.ndarray], Any], cfg: PerceptionConfig,
            clock: _Clock, n_read: int, n_outliers: int, frames: list[DepthFrame] | None = None,
            colors: np.ndarray | None = None) -> DetectResult:
    from .bedframe import transform_detection
    from .fusion import Fusion, vgn_origin

    casing_xy = points_bed[np.abs(points_bed[:, 2]) < cfg.detect.casing_band_m, :2]
    ref = casing_xy if len(casing_xy) else points_bed[:, :2]
    lo, hi = np.percentile(ref, 0.5, axis=0), np.percentile(ref, 99.5, axis=0)
    centre, members = best_region(detections, lo, hi, cfg.fusion.vgn_size_m)
    vgn = vgn_for(vgn_origin(Bed(), cfg.fusion, centre))
    clock.lap("tsdf")
    fused = Fusion(points_bed, normals_bed, vgn, colors)
    to_input = [transform_detection(d, frame.T_input_bed) for d in detections]
    return DetectResult(kind, detections, to_input, frame, fused, n_read, len(points_bed), n_outliers, members,
                        frames or [], clock.times, clock.cpu)


# ----------------------------------------------------------------------------- point clouds

def detect_cloud(cloud: Cloud, cfg: PerceptionConfig | None = None, seed: int = 0, where: str = "input",
                 progress: Callable[[str], None] | None = None, clock: _Clock | None = None,
                 ready_diameter_m: float | None = None) -> DetectResult:
    """Detect mushrooms in a point cloud (metres, any frame); its colours, where it has them, are a cue."""
    from .bedframe import find_bed_frame
    from .fusion import vgn_from_points
    from .inputs import check_cloud

    cfg = cfg or PerceptionConfig()
    clock = clock or _Clock(progress)
    points, normals, colors, n_out = clean_coloured_cloud(cloud.points, cloud.normals, cloud.colors, cfg)
    check_cloud(points, f"{where} (after the {1e3 * cfg.detect.voxel_m:g} mm voxel downsample and outlier removal)")
    clock.lap("downsample")
    frame = find_bed_frame(points, cfg.estimate.plane_threshold_m, cfg.estimate.min_height_m, seed,
                           normals=normals, where=where)
    bed_pts = frame.to_bed(points)
    keep = (bed_pts[:, 2] > -cfg.detect.max_height_m) & (bed_pts[:, 2] < cfg.detect.max_height_m)
    bed_pts = bed_pts[keep]
    bed_normals = None if normals is None else normals[keep] @ frame.T_bed_input[:3, :3].T
    bed_colors = None if colors is None else colors[keep]
    clock.lap("bed frame")
    detections = _estimate(bed_pts, cfg, seed, bed_colors, ready_diameter_m)
    clock.lap("estimation")
    bed_normals = oriented_normals(bed_pts, bed_normals, cfg.detect.voxel_m)
    return _finish("cloud", frame, bed_pts, bed_normals, detections,
                   lambda origin: vgn_from_points(bed_pts, origin, cfg.fusion), cfg, clock, cloud.n_read, n_out,
                   colors=bed_colors)


# ----------------------------------------------------------------------------- recordings

def check_poses(frames: Sequence[DepthFrame], where: str) -> None:
    """Refuse poses that cannot be in the depth images' units: cameras farther apart than any
    recording of one bed could have them, for the depths read."""
    centres = np.array([f.pose[:3, 3] for f in frames])
    reach = max(float(f.depth_m.max()) for f in frames)
    spread = float(np.max(np.ptp(centres, axis=0))) if len(frames) > 1 else 0.0
    if spread > 10.0 * reach + 2.0:
        raise ConfigError(f"{where}: the camera positions span {spread:.4g} m but the depth images reach only "
                          f"{reach:.3g} m: are the pose translations in the --units given?")


def view_agreement(frames: Sequence[DepthFrame], poses: Sequence[np.ndarray], box: tuple[np.ndarray, np.ndarray],
                   min_z_m: float, stride: int = PREVIEW_STRIDE) -> np.ndarray:
    """Per view, the share of its points standing over ``min_z_m`` (bed frame: the mushrooms; a
    casing plane agrees with itself under any shift along it) that lie within ``AGREE_M`` of
    another view's points; NaN for a view with fewer than 50 such points, 0 when the median view
    has over 500 and this one under 5% of that (it lands off the bed)."""
    from scipy.spatial import cKDTree

    clouds = []
    for f, p in zip(frames, poses, strict=True):
        w = f.points_world(stride, pose=p)
        clouds.append(w[np.all((w >= box[0]) & (w <= box[1]), axis=1)])
    out = np.full(len(frames), np.nan)
    n_high = np.array([int(np.count_nonzero(c[:, 2] > min_z_m)) for c in clouds])
    for k, c in enumerate(clouds):
        high = c[c[:, 2] > min_z_m]
        others = [o for j, o in enumerate(clouds) if j != k and len(o)]
        if len(high) < 50 or not others:
            if len(high) < 0.05 * np.median(n_high) and np.median(n_high) >= 500:
                out[k] = 0.0      # the others see the mushrooms; this view, put where it is, does not
            continue
        d, _ = cKDTree(np.vstack(others)).query(high, distance_upper_bound=AGREE_M)
        out[k] = float(np.mean(np.isfinite(d)))
    return out


def detect_recording(rec: Recording, cfg: PerceptionConfig | None = None, seed: int = 0,
                     progress: Callable[[str], None] | None = None, clock: _Clock | None = None,
                     ready_diameter_m: float | None = None) -> DetectResult:
    """Detect mushrooms in a recording: bed frame from the frames, ICP, TSDF, estimation."""
    from .bedframe import find_bed_frame
    from .fusion import fuse, vgn_from_frames
    from .inputs import check_cloud
    from .scan import refine_poses

    cfg = cfg or PerceptionConfig()
    clock = clock or _Clock(progress)
    where = str(rec.folder)
    frames = rec.frames
    check_poses(frames, where)
    preview = np.vstack([f.points_world(PREVIEW_STRIDE) for f in frames])
    check_cloud(preview, f"{where} (all depth pixels)")
    frame = find_bed_frame(preview, cfg.estimate.plane_threshold_m, cfg.estimate.min_height_m, seed,
                           camera_centres=[f.pose[:3, 3] for f in frames], where=where)
    t_bed = frame.T_bed_input
    bed_frames = [replace(f, pose=t_bed @ f.pose, true_pose=None if f.true_pose is None else t_bed @ f.true_pose)
                  for f in frames]
    heights = np.array([f.pose[2, 3] for f in bed_frames])
    if np.median(heights) < 0.02:
        raise ConfigError(f"{where}: the cameras are {np.median(heights):.3g} m from the casing plane (median): "
                          f"the poses do not look at the bed")
    pre = frame.to_bed(preview)
    d = cfg.detect
    casing = pre[np.abs(pre[:, 2]) < d.casing_band_m]
    lo_xy = np.percentile(casing[:, :2], 0.5, axis=0) - d.margin_m
    hi_xy = np.percentile(casing[:, :2], 99.5, axis=0) + d.margin_m
    box = (np.array([*lo_xy, -0.02 - d.casing_band_m]), np.array([*hi_xy, d.max_height_m]))
    clock.lap("bed frame")
    refined = refine_poses(bed_frames, cfg.scan, crop=box)
    agree = view_agreement(bed_frames, refined, box, cfg.estimate.min_height_m)
    known = np.isfinite(agree)
    worst = int(np.nanargmin(agree)) if known.any() else 0
    if known.sum() > 2 and agree[worst] < 0.5 * np.median(agree[known]) and np.median(agree[known]) > 0.3:
        raise ConfigError(f"{rec.files[worst]}: this view disagrees with the others ({100 * agree[worst]:.0f}% of "
                          f"its points over the casing within {1e3 * AGREE_M:g} mm of theirs, median view "
                          f"{100 * np.median(agree[known]):.0f}%): its pose is not where the image was taken")
    clock.lap("icp")
    fused = fuse(bed_frames, refined, box, cfg.fusion)
    if len(fused.points) < 100:
        raise ConfigError(f"{where}: the fused surface has {len(fused.points)} points: the views do not overlap "
                          f"(fusion.min_views = {cfg.fusion.min_views})")
    clock.lap("fusion")
    detections = _estimate(fused.points, cfg, seed, fused.colors, ready_diameter_m)
    clock.lap("estimation")
    n_pixels = int(sum(int(np.count_nonzero(f.depth_m > 0)) for f in frames))
    refined_frames = [replace(f, pose=p) for f, p in zip(bed_frames, refined, strict=True)]
    return _finish("recording", frame, fused.points, fused.normals, detections,
                   lambda origin: vgn_from_frames(bed_frames, refined, origin, cfg.fusion), cfg, clock,
                   n_pixels, 0, refined_frames)


def detect(path: str | Path, units: str = "m", cfg: PerceptionConfig | None = None, seed: int = 0,
           progress: Callable[[str], None] | None = None, topic: str | None = None, info_topic: str | None = None,
           tf_topic: str | None = None, max_frames: int | None = None,
           ready_diameter_m: float | None = None) -> DetectResult:
    """Read INPUT (a .ply/.pcd cloud, a recording folder or a ROS bag) and detect every mushroom.
    ``topic``, ``info_topic``, ``tf_topic`` (default /tf) and ``max_frames`` (default
    ``rosbag.MAX_FRAMES``; 0 = all) choose what a bag gives (``rosbag.py``)."""
    from .inputs import Cloud, read_cloud, read_recording
    from .rosbag import MAX_FRAMES, is_bag, read_bag

    path = Path(path)
    clock = _Clock(progress)
    if is_bag(path):
        frames = MAX_FRAMES if max_frames is None else max_frames
        data, name = read_bag(path, units, topic, info_topic, tf_topic, frames)
        clock.lap("read")
        if isinstance(data, Cloud):
            return detect_cloud(data, cfg, seed, where=f"{path} {name}", clock=clock,
                                ready_diameter_m=ready_diameter_m)
        return detect_recording(data, cfg, seed, clock=clock, ready_diameter_m=ready_diameter_m)
    given = [opt for opt, v in (("--topic", topic), ("--info-topic", info_topic), ("--tf-topic", tf_topic),
                                ("--max-frames", max_frames)) if v is not None]
    if given:
        raise ConfigError(f"{path}: {', '.join(given)} apply to ROS bags only (a .bag or .mcap file, or a folder "
                          f"with metadata.yaml)")
    if path.is_dir():
        rec = read_recording(path, units)
        clock.lap("read")
        return detect_recording(rec, cfg, seed, clock=clock, ready_diameter_m=ready_diameter_m)
    if not path.exists():
        raise ConfigError(f"{path}: no such file or folder")
    cloud = read_cloud(path, units)
    clock.lap("read")
    return detect_cloud(cloud, cfg, seed, where=str(path), clock=clock, ready_diameter_m=ready_diameter_m)


# ----------------------------------------------------------------------------- outputs

def _det_list(dets: Sequence[Detection]) -> list[dict[str, object]]:
    return [{"id": i, **{k: v for k, v in d.to_dict().items() if k != "cap_height"}} for i, d in enumerate(dets)]


def _matrix(t: np.ndarray) -> list[list[float]]:
    return [[round(float(v), 9) for v in row] for row in t]


def load_transform(path: str | Path, units: str) -> np.ndarray:
    """A 4x4 rigid transform from YAML/JSON (a bare matrix or ``{T: ...}``), translation in ``units``."""
    from .inputs import parse_pose, unit_scale

    data = read_yaml(path)
    if isinstance(data, dict) and len(data) == 1:
        data = next(iter(data.values()))
    return parse_pose(data, str(path), unit_scale(units))


def truth_in_bed_frame(scene: Scene, t_input_truth: np.ndarray, frame: BedFrame) -> Scene:
    """The bed file's mushrooms moved into the bed frame (for the picture)."""
    from .synthetic import moved_spec

    t = frame.T_bed_input @ t_input_truth
    return Scene(scene.bed, tuple(moved_spec(m, t) for m in scene.mushrooms))


def write_detect_outputs(result: DetectResult, out: Path, source: str, units: str, cfg: PerceptionConfig,
                         truth: Scene | None = None, t_input_truth: np.ndarray | None = None,
                         plot: bool = True) -> dict[str, object] | None:
    """Write DIR's files (module docstring); return the metrics when ``truth`` is given."""
    import open3d as o3d

    from .bedframe import invert, transform_detection
    from .inputs import dump_json
    from .metrics import evaluate

    out.mkdir(parents=True, exist_ok=True)
    t_it = np.eye(4) if t_input_truth is None else t_input_truth
    frame = result.frame
    times = {k: round(v, 4) for k, v in result.times_s.items()}
    cpu = {k: round(v, 4) for k, v in result.cpu_s.items()}
    processing = {"kind": result.kind, "voxel_m": cfg.detect.voxel_m if result.kind == "cloud" else cfg.fusion.voxel_m,
                  "n_read": result.n_read, "n_used": result.n_used, "n_outliers_removed": result.n_outliers,
                  "up_from": frame.up_from, "casing_fraction": round(frame.casing_fraction, 4),
                  "times_s": times, "total_s": round(result.total_s, 4), "cpu_s": cpu,
                  "peak_rss_mb": round(peak_rss_mb(), 1)}
    doc = {
        "input": source, "input_units": units, "units": "m", "frame": "input",
        "mushrooms": _det_list(result.detections_input),
        "casing_plane_input": {"normal": [round(float(v), 9) for v in frame.plane_input.normal],
                               "offset_m": round(float(frame.plane_input.offset), 9)},
        "bed_frame": {"T_input_bed": _matrix(frame.T_input_bed),
                      "about": "casing plane z = 0, z up (the side the caps stand on); p_input = T_input_bed p_bed",
                      "mushrooms": _det_list(result.detections)},
        "processing": processing,
    }
    dump_json(out / "detections.json", doc)
    o3d.io.write_point_cloud(str(out / "cloud.ply"), result.fusion.point_cloud())
    vgn = result.fusion.vgn
    vgn.save(str(out / "tsdf.npy"))
    dump_json(out / "tsdf.json", {"frame": "bed", "origin_m": [round(float(v), 6) for v in vgn.origin],
                                  "voxel_m": vgn.voxel_m, "resolution": int(vgn.grid.shape[0]),
                                  "T_input_bed": _matrix(frame.T_input_bed),
                                  "detections_inside": result.region_members,
                                  "source": "TSDF of the depth frames" if result.kind == "recording"
                                  else "distance to the cloud, signed by its height map (fusion.vgn_from_points)"})
    truth_bed = truth_in_bed_frame(truth, t_it, frame) if truth is not None and truth.mushrooms else None
    if plot:
        from .plot import plot_top_side

        plot_top_side(result.fusion.points, result.detections, out / "detections.png", truth=truth_bed,
                      region=(vgn.origin, cfg.fusion.vgn_size_m))
    if truth is None or not truth.mushrooms:
        return None
    t_ti = invert(t_it)
    in_truth = [transform_detection(d, t_ti) for d in result.detections_input]
    metrics = evaluate(in_truth, truth).to_dict()
    metrics["frame"] = "truth (bed file) frame, detections mapped from the input frame by inv(T_input_truth)"
    metrics["processing"] = processing
    dump_json(out / "metrics.json", metrics)
    return metrics


STAGE_NAMES = ("read", "downsample", "bed frame", "icp", "fusion", "estimation", "tsdf")


@click.command("detect")
@click.argument("input_path", metavar="INPUT", type=click.Path())
@click.option("--out", type=click.Path(file_okay=False), required=True, help="output folder")
@click.option("--units", type=click.Choice(sorted(("m", "mm"))), default="m", show_default=True,
              help="length unit of the cloud's coordinates or of the recording's pose translations")
@click.option("--voxel-m", type=float, default=None,
              help="downsampling voxel of a point cloud (m; default detect.voxel_m = 0.0015)")
@click.option("--truth", "truth_path", type=click.Path(dir_okay=False), default=None,
              help="bed file with the true mushrooms: writes metrics.json")
@click.option("--truth-transform", "truth_transform", type=click.Path(dir_okay=False), default=None,
              help="YAML/JSON 4x4 T_input_truth: the bed file's frame in the input frame (translation in --units)")
@click.option("--seed", type=int, default=0, show_default=True, help="seed of RANSAC and the fits' subsamples")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="configuration file (YAML); its perception: section applies")
@click.option("--no-plot", is_flag=True, help="skip detections.png")
@click.option("--topic", default=None,
              help="ROS bag: the PointCloud2 or depth Image topic (default: the bag's only one)")
@click.option("--info-topic", "info_topic", default=None,
              help="ROS bag: the depth images' CameraInfo topic (default: the image topic's sibling camera_info, "
                   "or the bag's only one)")
@click.option("--tf-topic", "tf_topic", default=None,
              help="ROS bag: the TF topic with the camera poses  [default: /tf; /tf_static is read too]")
@click.option("--max-frames", "max_frames", type=click.IntRange(min=0), default=None,
              help="ROS bag: depth images used, evenly spaced over the topic; 0 = all  [default: 30]")
@click.option("--rerun", "rerun_path", type=click.Path(dir_okay=False), default=None,
              help="also write a Rerun recording (.rrd), in the bed frame: the cloud estimation saw, VGN's TSDF "
                   "surface, the views, the detections (and --truth's mushrooms)")
def detect_cmd(input_path: str, out: str, units: str, voxel_m: float | None, truth_path: str | None,
               truth_transform: str | None, seed: int, config_path: str | None, no_plot: bool, topic: str | None,
               info_topic: str | None, tf_topic: str | None, max_frames: int | None,
               rerun_path: str | None = None) -> None:
    """Detect mushrooms in your own point cloud (.ply/.pcd), depth recording folder or ROS bag."""
    if rerun_path is not None:
        from ..report.recording import check_rrd_path

        check_rrd_path(rerun_path)
    full = load_config(config_path)
    cfg = full.perception
    if voxel_m is not None:
        cfg = cfg.replace(detect={"voxel_m": voxel_m})
    truth = load_scene(truth_path) if truth_path else None
    t_truth = load_transform(truth_transform, units) if truth_transform else None
    if t_truth is not None and truth is None:
        raise ConfigError("--truth-transform needs --truth")
    result = detect(input_path, units, cfg, seed, topic=topic, info_topic=info_topic, tf_topic=tf_topic,
                    max_frames=max_frames, ready_diameter_m=full.harvest.min_cap_diameter_m)
    metrics = write_detect_outputs(result, Path(out), str(input_path), units, cfg, truth, t_truth, plot=not no_plot)
    times = "  ".join(f"{k} {v:.2f} s" for k, v in result.times_s.items())
    click.echo(f"{len(result.detections)} mushrooms detected in {result.kind} {input_path} "
               f"({result.n_read} points read, {result.n_used} used); {times}; total {result.total_s:.2f} s; "
               f"peak memory {peak_rss_mb():.0f} MiB")
    if metrics is not None:
        click.echo(f"recall {metrics['recall']:.3f}  precision {metrics['precision']:.3f}  "
                   f"apex error median {metrics['apex_error_mm']['median']} mm  "
                   f"axis error median {metrics['axis_error_deg']['median']} deg  "
                   f"cap diameter error median {metrics['cap_diameter_error_mm']['median']} mm")
    click.echo(f"wrote {out}/detections.json, detections.png, tsdf.npy, tsdf.json, cloud.ply"
               + (", metrics.json" if metrics is not None else ""))
    if rerun_path is not None:
        from ..report.recording import Recording

        with Recording(rerun_path, name=f"detect {input_path}") as rec:
            if truth is not None and truth.mushrooms:
                t_it = np.eye(4) if t_truth is None else t_truth
                rec.log_scene(truth_in_bed_frame(truth, t_it, result.frame), tray=False)
            rec.log_perception(result)
        click.echo(f"wrote {rerun_path}")
