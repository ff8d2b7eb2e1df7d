"""Rerun recordings (``.rrd``) of a harvest: what the scan saw, which grasps were found and chosen,
and how the master simulation carried out the plan, to scrub through in 3D with the Rerun viewer
(``rerun FILE.rrd``, a separate install of the same version: ``pip install rerun-sdk==<pinned>``).

Nothing is sent anywhere: a ``Recording`` writes only its file (Rerun's file sink; no viewer is
spawned, no server is connected to or served). Rerun's usage analytics belong to its viewer and
are never started by the file sink (a run with a fresh home folder leaves no analytics config
and opens no socket); ``TELEMETRY_ENABLED=false`` is set before Rerun is imported, which keeps the
SDK's OpenTelemetry tracing (its only other exporter) off whatever the environment says.
``rerun analytics disable`` turns the viewer's analytics off on a machine that opens the files.

Layout (metres, world frame, z up; quaternions [x, y, z, w], Rerun's order too). One timeline,
``sim_time``, in simulated seconds (a duration); what has no simulated time (a scan, the grasps)
is static unless a time is given:

- ``world/scan/cloud`` the fused cloud (coloured by height), ``world/scan/normals`` some of its
  normals, ``world/scan/tsdf_surface`` the zero crossing of VGN's TSDF grid (points: there is no
  surface mesh), ``world/scan/tsdf_volume`` VGN's cube, ``world/scan/views/<i>`` the camera poses
  (pinhole frustums);
- ``world/detections/{apex,axis,cap}``: each detection's apex (labelled with its number and
  score), its axis (an arrow up from the apex) and its cap rim (a circle of the cap diameter in
  the plane normal to the axis, at the top of the margin band, as ``detections.png`` draws it);
- ``world/grasps/candidates`` each grasp's open hand (finger, palm, finger) coloured by quality,
  ``world/grasps/chosen`` the chosen one in red, ``world/grasps/target`` its mushroom's rim;
- ``world/bed/{tray,mushrooms}`` a bed file's tray and mushrooms (the truth, for ``plan``);
- ``world/plan/{tcp,cap}`` the master's TCP and held cap point on the timeline,
  ``world/plan/hand`` the hand's pose (axes), ``world/plan/{tcp_path,cap_path}`` the whole paths,
  ``world/plan/waypoints``, ``world/plan/samples`` each MPPI update's sampled TCP paths coloured by
  cost (bright: cheap) and ``world/plan/best_sample`` its lowest-cost one (red);
- ``plots/grip/*`` (N), ``plots/stress/*`` (Pa), ``plots/cost/*`` (the cost terms and their
  total per step), ``plots/mppi/best_sample_cost``, ``plots/tilt_deg``; ``events`` text lines
  (the root's failure);
- ``world/bodies/<name>`` (``log_bodies``) and any ``log_scalar`` path, for the harvest loop.
"""

from __future__ import annotations

import os

# Before Rerun is imported: its SDK exports OpenTelemetry traces only where this is true.
os.environ["TELEMETRY_ENABLED"] = "false"

import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ..config import ConfigError

if TYPE_CHECKING:
    from ..scene import Scene

# What it draws (grasps, detections, the TSDF grid, plans) it reads by attribute only: importing
# those packages here, even for type checking, would make ``report`` depend on the packages that
# use it (perception's and grasping's commands write recordings).
Grasp = TargetSelection = Detection = VgnGrid = PlanResult = Any

TIMELINE = "sim_time"
APPLICATION_ID = "mushroom_harvest"
MAX_NORMALS = 2000            # normals drawn of the cloud (evenly spaced)
NORMAL_LENGTH_M = 0.004
AXIS_LENGTH_M = 0.03          # the detection axis arrow, up from the apex (as detections.png)
RIM_AT = 0.75                 # the cap rim lies this share of the cap height below the apex
FINGER_M = 0.045              # drawn finger length: from the palm to the TCP plus the pad's half
PAD_BEYOND_TCP_M = 0.01       # the finger tip beyond the TCP along the approach
RED = (230, 40, 40)
GREY = (150, 150, 150)
# viridis at 0, 1/4, 1/2, 3/4, 1
_RAMP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=float)


def check_rrd_path(path: str | Path) -> Path:
    """``path`` as a recording file: it must end in ``.rrd`` (what the viewer opens) and not be a folder."""
    p = Path(path)
    if p.suffix.lower() != ".rrd":
        raise ConfigError(f"--rerun {path}: a Rerun recording must end in .rrd")
    if p.is_dir():
        raise ConfigError(f"--rerun {path}: is a folder")
    return p


def ramp(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """RGB (N, 3) uint8 of ``values`` on a viridis-like ramp from ``lo`` (dark) to ``hi`` (bright);
    non-finite values grey."""
    v = np.asarray(values, dtype=float).reshape(-1)
    finite = np.isfinite(v)
    out = np.tile(np.array(GREY, dtype=np.uint8), (len(v), 1))
    if not finite.any():
        return out
    lo = float(np.min(v[finite])) if lo is None else lo
    hi = float(np.max(v[finite])) if hi is None else hi
    s = np.clip((v[finite] - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.full(int(finite.sum()), 0.5)
    x = s * (len(_RAMP) - 1)
    i = np.minimum(x.astype(int), len(_RAMP) - 2)
    f = (x - i)[:, None]
    out[finite] = np.round(_RAMP[i] * (1.0 - f) + _RAMP[i + 1] * f).astype(np.uint8)
    return out


def circle(centre: np.ndarray, normal: np.ndarray, diameter: float, n: int = 48) -> np.ndarray:
    """(n, 3) closed circle of ``diameter`` about ``centre`` in the plane normal to ``normal``."""
    u = np.asarray(normal, dtype=float)
    u = u / np.linalg.norm(u)
    e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    phi = np.linspace(0.0, 2.0 * np.pi, n)
    return np.asarray(centre) + 0.5 * diameter * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)


def cap_rim(apex: np.ndarray, axis: np.ndarray, cap_diameter: float, cap_height: float) -> np.ndarray:
    """A cap's rim circle (world frame), at the top of its margin band."""
    u = np.asarray(axis, dtype=float)
    return circle(np.asarray(apex) - RIM_AT * cap_height * u / np.linalg.norm(u), u, cap_diameter)


def open_hand(grasp: Grasp) -> np.ndarray:
    """(4, 3) the open hand of a grasp as one strip: finger tip, palm, palm, other finger tip."""
    a, y = grasp.approach, grasp.closing_axis
    pos = np.asarray(grasp.position, dtype=float)
    half = 0.5 * float(grasp.width) * y
    tip, palm = PAD_BEYOND_TCP_M * a, -(FINGER_M - PAD_BEYOND_TCP_M) * a
    return np.array([pos + half + tip, pos + half + palm, pos - half + palm, pos - half + tip])


def tsdf_zero_crossing(vgn: VgnGrid) -> np.ndarray:
    """Points (N, 3) where VGN's TSDF changes sign between two observed neighbouring voxels,
    placed by linear interpolation between their centres (grid value 0.5 is the surface, 0 is
    unobserved; ``fusion.py``'s convention)."""
    g = np.asarray(vgn.grid, dtype=float)
    seen, tsdf = g > 0.0, 2.0 * g - 1.0
    out: list[np.ndarray] = []
    for ax in range(3):
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[ax], b[ax] = slice(0, -1), slice(1, None)
        ta, tb = tsdf[tuple(a)], tsdf[tuple(b)]
        cross = seen[tuple(a)] & seen[tuple(b)] & (np.sign(ta) != np.sign(tb))
        idx = np.argwhere(cross).astype(float)
        if not len(idx):
            continue
        f = ta[cross] / (ta[cross] - tb[cross])
        idx[:, ax] += f
        out.append(np.asarray(vgn.origin, dtype=float) + vgn.voxel_m * (idx + 0.5))
    return np.vstack(out) if out else np.zeros((0, 3))


def _pose_parts(pose: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """(position, quaternion [x, y, z, w] or None) of a ``Pose``-like (``position``/``orientation``),
    a (position, quaternion) pair, a 4x4 matrix or a bare position."""
    from scipy.spatial.transform import Rotation

    if hasattr(pose, "position"):
        return np.asarray(pose.position, dtype=float), np.asarray(pose.orientation, dtype=float)
    if isinstance(pose, tuple) and len(pose) == 2:
        return np.asarray(pose[0], dtype=float), np.asarray(pose[1], dtype=float)
    arr = np.asarray(pose, dtype=float)
    if arr.shape == (4, 4):
        return arr[:3, 3], Rotation.from_matrix(arr[:3, :3]).as_quat()
    if arr.shape == (3,):
        return arr, None
    raise ValueError(f"not a pose: an array of shape {arr.shape}")


@dataclass
class RecordingSummary:
    """What a ``.rrd`` file holds, as Rerun's own reader sees it: the entity paths (with a leading
    ``/``), those with static data, each timeline's range per entity (s), the layouts (blueprints)."""

    entities: set[str] = field(default_factory=set)
    static: set[str] = field(default_factory=set)
    times_s: dict[str, dict[str, tuple[float, float]]] = field(default_factory=dict)   # timeline -> entity -> range
    blueprints: int = 0

    def time_range(self, timeline: str = TIMELINE, prefix: str = "/") -> tuple[float, float] | None:
        """The (first, last) time on ``timeline`` over the entities under ``prefix``."""
        ranges = [r for e, r in self.times_s.get(timeline, {}).items() if e.startswith(prefix)]
        return (min(r[0] for r in ranges), max(r[1] for r in ranges)) if ranges else None


def _seconds(column: Any) -> np.ndarray:
    import pyarrow as pa

    if pa.types.is_duration(column.type) or pa.types.is_timestamp(column.type):
        column = column.cast(pa.int64())
    return np.asarray(column.to_numpy(zero_copy_only=False), dtype=float) * 1e-9


def summarize(path: str | Path) -> RecordingSummary:
    """Read a recording back with ``rerun.chunk.RrdReader`` (the SDK's reader of .rrd files)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    out = RecordingSummary(blueprints=len(reader.blueprints()))
    for chunk in reader.stream().to_chunks():
        entity = chunk.entity_path
        if entity.startswith("/__"):   # the recording's properties
            continue
        out.entities.add(entity)
        if chunk.is_static:
            out.static.add(entity)
            continue
        batch = chunk.to_record_batch()
        for timeline in chunk.timeline_names:
            t = _seconds(batch.column(timeline))
            if not len(t):
                continue
            ranges = out.times_s.setdefault(timeline, {})
            lo, hi = ranges.get(entity, (np.inf, -np.inf))
            ranges[entity] = (min(lo, float(t.min())), max(hi, float(t.max())))
    return out


class Recording:
    """One ``.rrd`` file being written (module docstring: the layout); a context manager.

    Each ``log_*`` takes ``t_s``, the simulated time (s) on ``sim_time``; None logs static data.
    ``close`` writes a default layout (a 3D view beside one plot per logged ``plots/`` group)."""

    def __init__(self, path: str | Path, name: str = "", recording_id: str | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or str(uuid.uuid4()))
        self.rec.set_log_time_enabled(False)   # wall-clock and tick timelines off: sim_time only
        self.rec.set_log_tick_enabled(False)
        self.rec.save(self.path)
        if name:
            self.rec.send_recording_name(name)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._plots: list[str] = []
        self._events = False
        self._closed = False

    # ------------------------------------------------------------------ plumbing

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Write the layout, flush and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.rec.send_blueprint(self._blueprint(), make_active=True, make_default=True)
        self.rec.flush()
        self.rec.disconnect()

    def _blueprint(self) -> rrb.Blueprint:
        plots = [rrb.TimeSeriesView(origin=f"plots/{g}", name=g) for g in self._plots]
        side = [*plots, *([rrb.TextLogView(origin="events", name="events")] if self._events else [])]
        world = rrb.Spatial3DView(origin="world", name="world")
        return rrb.Blueprint(rrb.Horizontal(world, rrb.Vertical(*side), column_shares=[2, 1]) if side else world)

    def _at(self, t_s: float | None) -> bool:
        """Set the time for the next logs; whether they are static."""
        if t_s is None:
            return True
        self.rec.set_time(TIMELINE, duration=float(t_s))
        return False

    def _log(self, path: str, entity: Any, t_s: float | None) -> None:
        self.rec.log(path, entity, static=self._at(t_s))

    def _plot_group(self, path: str) -> None:
        """Note ``plots/<group>/...`` for the layout: one plot per group (a unit)."""
        parts = path.strip("/").split("/")
        if len(parts) > 1 and parts[0] == "plots" and parts[1] not in self._plots:
            self._plots.append(parts[1])

    # ------------------------------------------------------------------ generic

    def log_scalar(self, path: str, t_s: float, value: float) -> None:
        """One value of a time series at ``t_s``."""
        self._plot_group(path)
        self._log(path, rr.Scalars(float(value)), t_s)

    def log_series(self, path: str, t_s: Sequence[float] | np.ndarray, values: Sequence[float] | np.ndarray,
                   name: str | None = None, color: tuple[int, int, int] | None = None) -> None:
        """A whole time series at once (one row per time, ``send_columns``), its legend ``name``."""
        t = np.asarray(t_s, dtype=float)
        v = np.asarray(values, dtype=float)
        self._plot_group(path)
        self.rec.log(path, rr.SeriesLines(names=name or path.rsplit("/", 1)[-1], colors=color), static=True)
        self.rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                              columns=rr.Scalars.columns(scalars=v))

    def log_strip(self, path: str, t_s: float | None, points: np.ndarray, color: tuple[int, int, int] = (200, 200, 200),
                  radius_m: float = 0.004) -> None:
        """A polyline (an arm's links, say) at ``t_s``."""
        self._log(path, rr.LineStrips3D([np.asarray(points, dtype=float)], colors=color, radii=radius_m), t_s)

    def log_event(self, t_s: float | None, text: str, level: str = "INFO") -> None:
        """A line of text on the ``events`` log."""
        self._events = True
        self._log("events", rr.TextLog(text, level=level), t_s)

    def log_bodies(self, t_s: float | None, name_to_pose: Mapping[str, Any], path: str = "world/bodies",
                   axis_length_m: float = 0.02) -> None:
        """Each named body's pose at ``t_s`` (``world/bodies/<name>``): a pose (position and
        quaternion [x, y, z, w]: a ``Pose``, a pair or a 4x4 matrix) as a transform with axes, a
        bare position as a point."""
        static = self._at(t_s)
        for name, pose in name_to_pose.items():
            entity = f"{path}/{rr.escape_entity_path_part(str(name))}"
            position, quat = _pose_parts(pose)
            if quat is None:
                self.rec.log(entity, rr.Points3D([position], radii=0.003, labels=[str(name)]), static=static)
                continue
            self.rec.log(entity, rr.Transform3D(translation=position, quaternion=rr.Quaternion(xyzw=quat)),
                         rr.TransformAxes3D(axis_length_m), static=static)

    # ------------------------------------------------------------------ perception

    def log_cloud(self, points: np.ndarray, normals: np.ndarray | None = None, path: str = "world/scan",
                  t_s: float | None = None) -> None:
        """A point cloud coloured by height (``<path>/cloud``) and some of its normals (``<path>/normals``)."""
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        static = self._at(t_s)
        self.rec.log(f"{path}/cloud", rr.Points3D(pts, colors=ramp(pts[:, 2]), radii=0.0006), static=static)
        if normals is not None and len(normals) == len(pts) and len(pts):
            pick = np.linspace(0, len(pts) - 1, min(len(pts), MAX_NORMALS)).astype(int)
            n = np.asarray(normals, dtype=np.float32)[pick]
            self.rec.log(f"{path}/normals", rr.Arrows3D(vectors=NORMAL_LENGTH_M * n, origins=pts[pick],
                                                        colors=(120, 160, 220), radii=0.0002), static=static)

    def log_tsdf(self, vgn: VgnGrid, path: str = "world/scan", t_s: float | None = None) -> None:
        """VGN's grid: its surface as points (``<path>/tsdf_surface``) and its cube (``<path>/tsdf_volume``)."""
        static = self._at(t_s)
        surface = tsdf_zero_crossing(vgn)
        self.rec.log(f"{path}/tsdf_surface", rr.Points3D(surface.astype(np.float32), colors=(255, 160, 60),
                                                         radii=0.001), static=static)
        size = vgn.voxel_m * np.asarray(vgn.grid.shape, dtype=float)
        self.rec.log(f"{path}/tsdf_volume", rr.Boxes3D(mins=[vgn.origin], sizes=[size], colors=(255, 160, 60),
                                                       radii=0.0005), static=static)

    def log_views(self, frames: Sequence[Any], poses: Sequence[np.ndarray] | None = None, path: str = "world/scan",
                  t_s: float | None = None, frustum_m: float = 0.04) -> None:
        """The camera poses of a scan (``<path>/views/<i>``): pinhole frustums, OpenCV's optical frame."""
        static = self._at(t_s)
        for i, frame in enumerate(frames):
            pose = np.asarray(frame.pose if poses is None else poses[i], dtype=float)
            k = frame.intrinsics
            position, quat = _pose_parts(pose)
            entity = f"{path}/views/{i}"
            self.rec.log(entity, rr.Transform3D(translation=position, quaternion=rr.Quaternion(xyzw=quat)),
                         static=static)
            self.rec.log(entity, rr.Pinhole(focal_length=[k.fx, k.fy], principal_point=[k.cx, k.cy],
                                            width=k.width, height=k.height, camera_xyz=rr.ViewCoordinates.RDF,
                                            image_plane_distance=frustum_m), static=static)

    def log_detections(self, detections: Sequence[Detection], path: str = "world/detections",
                       t_s: float | None = None) -> None:
        """Every detection: apex with its number and score, axis arrow, cap rim circle."""
        static = self._at(t_s)
        if not detections:
            self.rec.log(path, rr.Clear(recursive=True), static=static)
            return
        apex = np.array([d.apex for d in detections], dtype=float)
        axis = np.array([d.axis for d in detections], dtype=float)
        score = np.array([d.score for d in detections], dtype=float)
        colours = ramp(score, 0.0, 1.0)
        labels = [f"#{i} {d.score:.2f}" for i, d in enumerate(detections)]
        self.rec.log(f"{path}/apex", rr.Points3D(apex, colors=colours, radii=0.002, labels=labels,
                                                 show_labels=True), static=static)
        self.rec.log(f"{path}/axis", rr.Arrows3D(vectors=AXIS_LENGTH_M * axis, origins=apex, colors=colours,
                                                 radii=0.0008), static=static)
        rims = [cap_rim(d.apex, d.axis, d.cap_diameter, d.cap_height) for d in detections]
        self.rec.log(f"{path}/cap", rr.LineStrips3D(rims, colors=colours, radii=0.0006,
                                                    labels=[f"#{i} {1e3 * d.cap_diameter:.0f} mm"
                                                            for i, d in enumerate(detections)]), static=static)

    def log_perception(self, result: Any, t_s: float | None = None) -> None:
        """A ``PerceptionResult`` (scan) or ``DetectResult`` (detect): cloud, TSDF surface, views,
        detections, in the frame the result is in (world; detect's: its bed frame)."""
        fusion = result.fusion
        self.log_cloud(fusion.points, getattr(fusion, "normals", None), t_s=t_s)
        if getattr(fusion, "vgn", None) is not None:
            self.log_tsdf(fusion.vgn, t_s=t_s)
        frames = getattr(result, "frames", None) or []
        poses = getattr(result, "poses", None)
        if frames:
            self.log_views(frames, poses if poses is not None and len(poses) == len(frames) else None, t_s=t_s)
        self.log_detections(result.detections, t_s=t_s)

    # ------------------------------------------------------------------ grasping

    def log_grasps(self, grasps: Sequence[Grasp], selection: TargetSelection | None = None,
                   detections: Sequence[Detection] | None = None, path: str = "world/grasps",
                   t_s: float | None = None) -> None:
        """Every grasp's open hand coloured by quality; the chosen one (``selection``) in red with
        its mushroom's rim (when ``detections`` are given)."""
        static = self._at(t_s)
        if grasps:
            quality = np.array([g.quality for g in grasps], dtype=float)
            self.rec.log(f"{path}/candidates", rr.LineStrips3D([open_hand(g) for g in grasps],
                                                               colors=ramp(quality, 0.0, 1.0), radii=0.0005,
                                                               labels=[f"g{j} {g.quality:.2f}"
                                                                       for j, g in enumerate(grasps)]),
                         static=static)
        if selection is None:
            return
        g = selection.grasp
        self.rec.log(f"{path}/chosen", rr.LineStrips3D([open_hand(g)], colors=RED, radii=0.0012,
                                                       labels=[f"chosen g{selection.grasp_index} {g.quality:.2f} "
                                                               f"-> #{selection.mushroom_index}"],
                                                       show_labels=True), static=static)
        if detections is not None and 0 <= selection.mushroom_index < len(detections):
            d = detections[selection.mushroom_index]
            rim = circle(d.apex - RIM_AT * d.cap_height * np.asarray(d.axis), d.axis, 1.2 * d.cap_diameter)
            self.rec.log(f"{path}/target", rr.LineStrips3D([rim], colors=RED, radii=0.0008), static=static)

    # ------------------------------------------------------------------ scene and plan

    def log_scene(self, scene: Scene, path: str = "world/bed", t_s: float | None = None, tray: bool = True) -> None:
        """A bed file's tray (a box under the casing, unless ``tray`` is off: a scene moved into
        another frame) and its mushrooms (stem axis, cap rim, apex with the id)."""
        static = self._at(t_s)
        if tray:
            sx, sy = scene.bed.size
            z = scene.bed.casing_height
            self.rec.log(f"{path}/tray", rr.Boxes3D(centers=[[0.0, 0.0, z - 0.005]], sizes=[[sx, sy, 0.01]],
                                                    colors=(140, 110, 80), radii=0.0005), static=static)
        if not scene.mushrooms:
            return
        m = scene.mushrooms
        stems = [np.array([np.asarray(s.position), s.apex]) for s in m]
        rims = [cap_rim(s.apex, s.axis, s.cap_diameter, s.cap_height) for s in m]
        self.rec.log(f"{path}/mushrooms", rr.LineStrips3D(stems + rims, colors=(200, 190, 170), radii=0.0005),
                     rr.Points3D([s.apex for s in m], radii=0.0015, labels=[f"id {s.id}" for s in m]),
                     static=static)

    def log_plan(self, result: PlanResult, t0_s: float = 0.0, path: str = "world/plan") -> None:
        """A plan: the master's TCP, cap and hand over ``sim_time`` (from ``t0_s``), the whole paths,
        the waypoints, each update's sampled TCP paths (where they were recorded) and the time series."""
        from ..task import CAP, HAND_QUAT, TCP, Q

        q = result.log.array()
        t = t0_s + np.asarray(result.log.t_s, dtype=float)
        times = [rr.TimeColumn(TIMELINE, duration=t)]
        self.rec.log(f"{path}/tcp", rr.Points3D.from_fields(radii=0.002, colors=(60, 200, 255)), static=True)
        self.rec.send_columns(f"{path}/tcp", indexes=times, columns=rr.Points3D.columns(positions=q[:, TCP]))
        self.rec.log(f"{path}/cap", rr.Points3D.from_fields(radii=0.002, colors=(255, 200, 60)), static=True)
        self.rec.send_columns(f"{path}/cap", indexes=times, columns=rr.Points3D.columns(positions=q[:, CAP]))
        self.rec.log(f"{path}/hand", rr.TransformAxes3D(0.02), static=True)
        self.rec.send_columns(f"{path}/hand", indexes=times,
                              columns=rr.Transform3D.columns(translation=q[:, TCP], quaternion=q[:, HAND_QUAT]))
        self.rec.log(f"{path}/tcp_path", rr.LineStrips3D([q[:, TCP]], colors=(60, 200, 255), radii=0.0004),
                     static=True)
        self.rec.log(f"{path}/cap_path", rr.LineStrips3D([q[:, CAP]], colors=(255, 200, 60), radii=0.0004),
                     static=True)
        if result.waypoints:
            self.rec.log(f"{path}/waypoints", rr.Points3D([w.position for w in result.waypoints], radii=0.0015,
                                                          colors=(255, 255, 255),
                                                          labels=[f"{w.label} {w.t:.2f} s" for w in result.waypoints]),
                         static=True)
        self.log_samples(result.log.samples, t0_s, path)
        self.log_series("plots/grip/grip_N", t, q[:, Q["grip_N"]], "grip (N)")
        self.log_series("plots/grip/grip_cmd_N", t, q[:, Q["grip_cmd_N"]], "commanded grip (N)")
        self.log_series("plots/grip/f_safe_N", t, np.full(len(t), result.f_safe_N), "f_safe (N)", RED)
        for name in ("von_mises_Pa", "axial_Pa", "bending_Pa", "torsion_Pa"):
            self.log_series(f"plots/stress/{name}", t, q[:, Q[name]], name)
        self.log_series("plots/stress/yield_Pa", t, np.full(len(t), result.yield_stress_Pa), "S_y", RED)
        for name, values in result.terms.values.items():
            self.log_series(f"plots/cost/{name}", t, np.asarray(values, dtype=float), name)
        self.log_series("plots/cost/total", t, np.asarray(result.terms.total, dtype=float), "total")
        if result.log.best_cost:
            self.log_series("plots/mppi/best_sample_cost", t[:-1][:len(result.log.best_cost)],
                            result.log.best_cost, "lowest sampled S")
        self.log_series("plots/tilt_deg", t, q[:, Q["tilt_deg"]], "stem tilt (deg)")
        if result.detached and result.detach_time_s is not None:
            stress = result.stress_at_detach or {}
            parts = ", ".join(f"{k} {v / 1e3:.1f} kPa" for k, v in stress.items())
            self.log_event(t0_s + result.detach_time_s, f"root failed ({result.motion}): {parts}; "
                                                        f"tilt {result.tilt_at_detach_deg:.1f} deg", "WARN")
        self.log_event(float(t[-1]), "goal reached" if result.reached_goal else "plan ended")

    def log_samples(self, samples: Iterable[Any], t0_s: float = 0.0, path: str = "world/plan") -> None:
        """Each MPPI update's sampled TCP paths (``planning.planner.RolloutSamples``) at its time:
        coloured by cost within the update (bright: cheap), the lowest-cost one red."""
        for s in samples:
            self._at(t0_s + s.t_s)
            cost = np.asarray(s.cost, dtype=float)
            finite = np.isfinite(cost)
            colours = ramp(-cost)   # bright = low cost
            labels = [f"S {c:.3g}" if ok else "invalid" for c, ok in zip(cost, finite, strict=True)]
            self.rec.log(f"{path}/samples", rr.LineStrips3D(list(s.tcp), colors=colours, radii=0.0002, labels=labels))
            self.rec.log(f"{path}/best_sample", rr.LineStrips3D([s.tcp[s.best]], colors=RED, radii=0.0005,
                                                                labels=[f"lowest S {cost[s.best]:.3g}"]))
