"""Reading a user's recorded data: point-cloud files and recording folders (``detect``'s inputs).

ROS bags (a ``PointCloud2`` topic gives a ``Cloud``, depth images with ``CameraInfo`` and ``/tf``
a ``Recording``) are read by ``rosbag.py``.

Point clouds: ``.ply`` or ``.pcd`` (Open3D's readers; ASCII or binary, with or without normals and
colours, which are kept: ``Cloud.colors``), coordinates in any frame, in metres or millimetres
(``units``). Everything downstream
works in metres: a millimetre cloud is scaled by 0.001 on reading, and "the input frame" means
the file's axes and origin with lengths in metres.

A recording folder (the layout ``detect.py`` documents; ``write_recording`` writes it)::

    recording.yaml            # or recording.json
    depth/000000.png          # 16-bit PNG, depth counts (x depth_unit_m), 0 = no reading
    depth/000001.npy          # or float .npy, metres, 0 or NaN = no reading

with ``recording.yaml``::

    intrinsics: {width: 848, height: 480, fx: 425.0, fy: 425.0, cx: 423.5, cy: 239.5}
    depth_unit_m: 0.001       # metres per PNG count (a RealSense's depth scale); .npy are metres
    frames:
      - depth: depth/000000.png
        pose: [[1, 0, 0, 0.1], [0, -1, 0, 0.0], [0, 0, -1, 0.45], [0, 0, 0, 1]]
      - depth: depth/000001.npy
        pose: {position: [0.1, 0.0, 0.45], orientation: [1, 0, 0, 0]}

A pose is ``T_input_camera`` (the camera's pose in the input frame; the camera frame is OpenCV's
optical frame: x right, y down, z along the line of sight), a 4x4 matrix or a position with a
quaternion [x, y, z, w]; its translation is in ``units``. ``intrinsics`` may also use RealSense's
names (``ppx``, ``ppy`` for cx, cy; ``model`` and ``coeffs``, which must be distortion-free), or be
the name of a JSON file in Open3D's format (``width``, ``height``, column-major
``intrinsic_matrix``, and ``depth_scale`` in counts per metre), which ``o3d.t.io.RSBagReader``'s
``save_frames`` writes next to its ``depth/`` PNGs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..config import ConfigError, read_yaml
from .camera import DepthFrame, Intrinsics

UNITS_M = {"m": 1.0, "mm": 0.001}
RECORDING_FILES = ("recording.yaml", "recording.yml", "recording.json")
MIN_POINTS = 100                  # a cloud with fewer points is refused
MIN_EXTENT_M, MAX_EXTENT_M = 0.02, 20.0   # the span a bed's cloud may have (m)


@dataclass(frozen=True)
class Cloud:
    """A point cloud in metres: points (N, 3), and normals (N, 3) and colours (N, 3, RGB in
    [0, 1]) when the file had them."""

    points: np.ndarray
    normals: np.ndarray | None
    n_read: int                   # points in the file, before dropping non-finite ones
    colors: np.ndarray | None = None


@dataclass(frozen=True)
class Recording:
    """Depth frames with their poses (``DepthFrame.pose`` = T_input_camera, metres), the folder or
    bag they came from, and where each frame came from (its image file, or its bag message), for
    errors that name a frame."""

    folder: Path
    frames: list[DepthFrame]
    files: list[Path | str]


def unit_scale(units: str) -> float:
    if units not in UNITS_M:
        raise ConfigError(f"--units = {units!r}: must be one of {', '.join(UNITS_M)}")
    return UNITS_M[units]


# ----------------------------------------------------------------------------- point clouds

def _magic_ok(path: Path) -> bool:
    """Whether the file starts like its format says (Open3D only warns on a file it cannot parse)."""
    head = path.read_bytes()[:2048]
    if path.suffix.lower() == ".ply":
        return head.startswith(b"ply")
    text = head.decode("latin-1")
    return any(line.split()[:1] in (["VERSION"], ["FIELDS"]) for line in text.splitlines() if line.strip())


def read_cloud(path: str | Path, units: str = "m") -> Cloud:
    """A ``.ply``/``.pcd`` cloud in metres; ConfigError (one line) if it is unreadable, empty or
    degenerate (fewer than ``MIN_POINTS`` finite points, all on a line, or a span that no bed
    has, which is what a wrong ``units`` gives)."""
    import open3d as o3d

    path = Path(path)
    scale = unit_scale(units)
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    if path.suffix.lower() not in (".ply", ".pcd"):
        raise ConfigError(f"{path}: unsupported point cloud format (expected .ply or .pcd)")
    try:
        ok = _magic_ok(path)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    if not ok:
        raise ConfigError(f"{path}: not a {path.suffix.lower()[1:].upper()} file (unreadable header)")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pc = o3d.io.read_point_cloud(str(path), format="auto", remove_nan_points=False, remove_infinite_points=False)
    points = np.asarray(pc.points, dtype=float)
    normals = np.asarray(pc.normals, dtype=float) if pc.has_normals() else None
    colors = np.asarray(pc.colors, dtype=float) if pc.has_colors() else None   # Open3D reads them as 0-1
    n_read = len(points)
    if n_read == 0:
        raise ConfigError(f"{path}: no points (empty or unreadable {path.suffix.lower()[1:].upper()} body)")
    finite = np.all(np.isfinite(points), axis=1)
    if normals is not None:
        normals = normals[finite]
    if colors is not None:
        colors = np.clip(colors[finite], 0.0, 1.0)
    points = points[finite] * scale
    check_cloud(points, str(path), units, n_read)
    return Cloud(points, normals, n_read, colors)


def check_cloud(points: np.ndarray, where: str, units: str = "m", n_read: int | None = None) -> None:
    """Refuse a cloud no bed can give, in one line."""
    n = len(points)
    if n < MIN_POINTS:
        extra = f" of {n_read} read (the rest are NaN or infinite)" if n_read is not None and n_read != n else ""
        raise ConfigError(f"{where}: only {n} finite points{extra}; a bed needs at least {MIN_POINTS}")
    span = float(np.max(np.ptp(points, axis=0)))
    if not MIN_EXTENT_M <= span <= MAX_EXTENT_M:
        hint = " (is it in millimetres? use --units mm)" if span > MAX_EXTENT_M and units == "m" else \
            " (is it in metres? use --units m)" if span < MIN_EXTENT_M and units == "mm" else ""
        raise ConfigError(f"{where}: the points span {span:.4g} m with --units {units}; a bed spans "
                          f"{MIN_EXTENT_M}-{MAX_EXTENT_M} m{hint}")
    sample = points if n <= 200_000 else points[np.random.default_rng(0).choice(n, 200_000, replace=False)]
    s = np.linalg.svd(sample - sample.mean(axis=0), compute_uv=False)
    if s[1] < 1e-3 * s[0]:
        raise ConfigError(f"{where}: degenerate cloud: all {n} points lie on a line")


# ----------------------------------------------------------------------------- recordings

def _number(where: str, value: Any, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where} = {value!r}: must be a finite number")
    if (lo is not None and value <= lo) or (hi is not None and value > hi):
        raise ConfigError(f"{where} = {value!r}: must be in ({lo}, {hi}]")
    return float(value)


def _open3d_intrinsics(path: Path, where: str) -> tuple[dict[str, Any], float | None]:
    """Open3D's intrinsic JSON: width, height, column-major intrinsic_matrix, depth_scale (counts/m)."""
    data = read_yaml(path)
    if not isinstance(data, dict) or "intrinsic_matrix" not in data:
        raise ConfigError(f"{where}: {path.name}: expected Open3D's intrinsic JSON with width, height and "
                          f"intrinsic_matrix")
    m = data["intrinsic_matrix"]
    if not isinstance(m, list) or len(m) != 9:
        raise ConfigError(f"{where}: {path.name}: intrinsic_matrix must be 9 numbers (column-major 3x3)")
    k = {"width": data.get("width"), "height": data.get("height"), "fx": m[0], "fy": m[4], "cx": m[6], "cy": m[7]}
    scale = data.get("depth_scale")
    unit = None if scale is None else 1.0 / _number(f"{where}: {path.name}: depth_scale", scale, 0.0)
    return k, unit


def parse_intrinsics(data: Any, folder: Path, where: str) -> tuple[Intrinsics, float | None]:
    """Intrinsics from the recording file (mapping, RealSense names, or an Open3D JSON file name),
    and the depth unit an Open3D file states (else None)."""
    unit = None
    if isinstance(data, str):
        file = folder / data
        if not file.is_file():
            raise ConfigError(f"{where}: intrinsics file {data!r} not found in {folder}")
        data, unit = _open3d_intrinsics(file, where)
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: intrinsics: expected a mapping (width, height, fx, fy, cx, cy) or a file name")
    d = dict(data)
    for ours, theirs in (("cx", "ppx"), ("cy", "ppy")):
        if ours not in d and theirs in d:
            d[ours] = d.pop(theirs)
    coeffs = d.pop("coeffs", None)
    model = d.pop("model", None)
    if coeffs is not None and (not isinstance(coeffs, list) or any(abs(float(c)) > 1e-9 for c in coeffs)):
        raise ConfigError(f"{where}: intrinsics.coeffs = {coeffs!r}: distortion is not modelled; undistort the "
                          f"depth images first (RealSense depth streams have none)")
    del model
    allowed = ("width", "height", "fx", "fy", "cx", "cy")
    for key in d:
        if key not in allowed:
            raise ConfigError(f"{where}: intrinsics.{key}: unknown key (allowed: {', '.join(allowed)}, ppx, ppy, "
                              f"model, coeffs)")
    for key in allowed:
        if key not in d:
            raise ConfigError(f"{where}: intrinsics: missing '{key}'")
    w, h = d["width"], d["height"]
    for key, v in (("width", w), ("height", h)):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= 16384:
            raise ConfigError(f"{where}: intrinsics.{key} = {v!r}: must be a whole number of pixels, 1-16384")
    fx = _number(f"{where}: intrinsics.fx", d["fx"], 0.0, 1e5)
    fy = _number(f"{where}: intrinsics.fy", d["fy"], 0.0, 1e5)
    cx = _number(f"{where}: intrinsics.cx", d["cx"])
    cy = _number(f"{where}: intrinsics.cy", d["cy"])
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise ConfigError(f"{where}: intrinsics: principal point ({cx}, {cy}) lies outside the {w} x {h} image")
    if not 0.2 < fx / fy < 5.0:
        raise ConfigError(f"{where}: intrinsics: fx = {fx} and fy = {fy} disagree (pixels that far from square "
                          f"are a typo)")
    return Intrinsics(w, h, fx, fy, cx, cy), unit


def parse_pose(data: Any, where: str, scale: float) -> np.ndarray:
    """T_input_camera from a 4x4 matrix or {position, orientation [x, y, z, w]}; translation x scale."""
    from scipy.spatial.transform import Rotation

    if isinstance(data, dict):
        if set(data) != {"position", "orientation"}:
            raise ConfigError(f"{where}: pose: expected keys position and orientation, got {sorted(data)}")
        p, q = data["position"], data["orientation"]
        if not (isinstance(p, list) and len(p) == 3 and isinstance(q, list) and len(q) == 4):
            raise ConfigError(f"{where}: pose: position must be 3 numbers and orientation 4 (x, y, z, w)")
        pv = np.array([_number(f"{where}: pose.position", v) for v in p])
        qv = np.array([_number(f"{where}: pose.orientation", v) for v in q])
        if np.linalg.norm(qv) < 1e-9:
            raise ConfigError(f"{where}: pose.orientation = {q}: a quaternion must not be zero")
        t = np.eye(4)
        t[:3, :3] = Rotation.from_quat(qv / np.linalg.norm(qv)).as_matrix()
        t[:3, 3] = pv * scale
        return t
    try:
        m = np.array(data, dtype=float)
    except (TypeError, ValueError):
        m = None
    if m is None or m.shape != (4, 4):
        raise ConfigError(f"{where}: pose: expected a 4x4 matrix or {{position, orientation}}")
    if not np.all(np.isfinite(m)):
        raise ConfigError(f"{where}: pose: not finite")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ConfigError(f"{where}: pose: the last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > 1e-3 or np.linalg.det(r) < 0:
        raise ConfigError(f"{where}: pose: the rotation part is not a rotation (|R^T R - I| = {err:.2g}, "
                          f"det = {np.linalg.det(r):.3g})")
    u, _, vt = np.linalg.svd(r)
    m[:3, :3] = u @ vt            # re-orthonormalise the rounding of a file
    m[:3, 3] *= scale
    return m


def _read_depth(file: Path, unit_m: float, where: str) -> np.ndarray:
    if not file.is_file():
        raise ConfigError(f"{where}: depth image {file} not found")
    suffix = file.suffix.lower()
    if suffix == ".npy":
        try:
            z = np.load(file, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{file}: cannot read as .npy ({exc})") from None
        if z.ndim != 2 or not np.issubdtype(z.dtype, np.floating):
            raise ConfigError(f"{file}: a .npy depth image must be a 2-D float array in metres, got {z.dtype} "
                              f"{z.shape}")
        z = np.where(np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)
        return z
    if suffix != ".png":
        raise ConfigError(f"{file}: depth images must be 16-bit .png (counts) or .npy (metres)")
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(file) as img:
            mode = img.mode
            arr = np.asarray(img)
    except (OSError, UnidentifiedImageError) as exc:
        raise ConfigError(f"{file}: cannot read as PNG ({exc})") from None
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32, np.uint32) or mode not in ("I;16", "I", "I;16B"):
        raise ConfigError(f"{file}: a depth PNG must be single-channel 16-bit, got mode {mode} {arr.shape}")
    return (arr.astype(np.float64) * unit_m).astype(np.float32)


def find_recording_file(folder: Path) -> Path | None:
    for name in RECORDING_FILES:
        if (folder / name).is_file():
            return folder / name
    return None


def read_recording(folder: str | Path, units: str = "m") -> Recording:
    """The frames of a recording folder, poses in metres; ConfigError (one line) for a missing or
    malformed recording file, a missing or unreadable image, intrinsics that do not fit the images,
    or a pose that is not a rigid transform."""
    folder = Path(folder)
    scale = unit_scale(units)
    file = find_recording_file(folder)
    if file is None:
        raise ConfigError(f"{folder}: no {' or '.join(RECORDING_FILES[::2])} (the recording layout: docs/detect.md)")
    where = str(file)
    data = read_yaml(file)
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping with intrinsics and frames")
    for key in data:
        if key not in ("intrinsics", "depth_unit_m", "frames"):
            raise ConfigError(f"{where}: unknown key '{key}' (allowed: intrinsics, depth_unit_m, frames)")
    if "intrinsics" not in data:
        raise ConfigError(f"{where}: missing 'intrinsics'")
    k, file_unit = parse_intrinsics(data["intrinsics"], folder, where)
    unit = data.get("depth_unit_m", file_unit if file_unit is not None else 0.001)
    unit = _number(f"{where}: depth_unit_m", unit, 0.0, 1.0)
    items = data.get("frames")
    if not isinstance(items, list) or not items:
        raise ConfigError(f"{where}: frames: expected a non-empty list of {{depth, pose}}")
    frames: list[DepthFrame] = []
    files: list[Path | str] = []
    for i, item in enumerate(items):
        at = f"{where}: frames[{i}]"
        if not isinstance(item, dict) or set(item) != {"depth", "pose"}:
            raise ConfigError(f"{at}: expected exactly the keys depth and pose (one pose per image)")
        if not isinstance(item["depth"], str):
            raise ConfigError(f"{at}.depth: expected a file name")
        path = folder / item["depth"]
        pose = parse_pose(item["pose"], at, scale)
        z = _read_depth(path, unit, at)
        if z.shape != (k.height, k.width):
            raise ConfigError(f"{path}: image is {z.shape[1]} x {z.shape[0]} px but the intrinsics say "
                              f"{k.width} x {k.height}")
        if not np.any(z > 0):
            raise ConfigError(f"{path}: no valid depth pixels")
        frames.append(DepthFrame(z, k, pose))
        files.append(path)
    return Recording(folder, frames, files)


def write_recording(folder: str | Path, frames: Sequence[DepthFrame], poses: Sequence[np.ndarray] | None = None,
                    units: str = "m", fmt: str = "png", depth_unit_m: float = 0.001) -> Path:
    """Write frames in the recording layout (``poses`` default: the frames' own; translations
    written in ``units``); returns the recording file. PNG depth is rounded to ``depth_unit_m``
    (the simulated camera already quantises to 1 mm, so its frames survive unchanged)."""
    folder = Path(folder)
    scale = unit_scale(units)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    poses = [f.pose for f in frames] if poses is None else list(poses)
    k = frames[0].intrinsics
    items = []
    for i, (f, pose) in enumerate(zip(frames, poses, strict=True)):
        name = f"depth/{i:06d}.{fmt}"
        if fmt == "png":
            from PIL import Image

            counts = np.clip(np.rint(f.depth_m.astype(np.float64) / depth_unit_m), 0, 65535).astype(np.uint16)
            Image.fromarray(counts).save(folder / name)
        elif fmt == "npy":
            np.save(folder / name, f.depth_m.astype(np.float32))
        else:
            raise ValueError(f"fmt = {fmt!r}: png or npy")
        p = np.array(pose, dtype=float)
        p[:3, 3] /= scale
        items.append({"depth": name, "pose": [[float(v) for v in row] for row in p]})
    data = {"intrinsics": {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
            "depth_unit_m": depth_unit_m, "frames": items}
    out = folder / "recording.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
    return out


def write_cloud(path: str | Path, points_m: np.ndarray, normals: np.ndarray | None = None, units: str = "m",
                ascii_: bool = False, colors: np.ndarray | None = None) -> None:
    """Write a cloud (metres in) as .ply/.pcd in ``units``; ``colors`` RGB in [0, 1]."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_m) / unit_scale(units)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=float))
    if not o3d.io.write_point_cloud(str(path), pc, write_ascii=ascii_):
        raise ConfigError(f"{path}: cannot write")


def dump_json(path: str | Path, data: Any) -> None:
    Path(path).write_text(json.dumps(data, indent=2))
