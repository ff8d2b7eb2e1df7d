"""Reading ROS bags for ``detect``: ROS 1 ``.bag`` files and ROS 2 bags (a folder holding
``metadata.yaml`` with sqlite3 ``.db3`` or ``.mcap`` storage, or one such file alone), through the
pure-Python ``rosbags`` library, so no ROS installation is needed.

A bag gives one of ``detect``'s two inputs, from one topic (``--topic``, or the only candidate):

- a ``sensor_msgs/msg/PointCloud2`` topic: its last message's x, y, z (float32 or float64
  fields at any offset, any ``point_step``/``row_step``, either byte order; NaN points dropped;
  ``normal_x/y/z`` kept when present), in the message's own frame: the ``Cloud`` a .ply gives;
- a depth ``sensor_msgs/msg/Image`` topic (``16UC1`` millimetres, ``32FC1`` metres, 0 or NaN = no
  reading) with its ``sensor_msgs/msg/CameraInfo`` and the camera's poses from ``/tf`` (plus
  ``/tf_static``): the ``Recording`` a folder gives. An image's pose is the chain of transforms
  from the root of its TF tree (the world) to the image's ``header.frame_id`` (the optical frame,
  as ROS camera drivers stamp depth images), each moving transform taken at its sample nearest the
  image's stamp.

ROS lengths are metres (REP 103); ``--units`` still scales the cloud's coordinates and the TF
translations, as it does for files. Transforms are ``T_parent_child`` with quaternions
[x, y, z, w], as TF's ``geometry_msgs/msg/Transform`` stores them.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..config import ConfigError
from .camera import DepthFrame, Intrinsics
from .inputs import Cloud, Recording, check_cloud, parse_intrinsics, unit_scale

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import TopicInfo

BAG_SUFFIXES = (".bag", ".mcap", ".db3")
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
IMAGE_TYPE = "sensor_msgs/msg/Image"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
TF_STATIC_TOPIC = "/tf_static"
DEPTH_ENCODINGS = {"16UC1": ("u2", 0.001), "mono16": ("u2", 0.001), "32FC1": ("f4", 1.0)}  # dtype, m per unit
POINT_FIELD_TYPES = {7: "f4", 8: "f8"}   # PointField.datatype read: FLOAT32, FLOAT64
MAX_TF_GAP_S = 0.5          # an image whose nearest camera transform is farther in time has no known pose
MAX_FRAMES = 30             # depth images used from a bag by default (evenly spaced over the topic)


def is_bag(path: Path) -> bool:
    """Whether ``path`` names a ROS bag: a .bag/.mcap/.db3 file, or a folder with metadata.yaml."""
    return path.suffix.lower() in BAG_SUFFIXES or (path.is_dir() and (path / "metadata.yaml").is_file())


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 300 else text[:297] + "..."


@contextmanager
def open_bag(path: Path) -> Iterator[AnyReader]:
    """An open ``rosbags`` reader of the bag; its errors become one-line ConfigErrors. Bags that
    carry no message definitions (ROS 2 before Iron) are read with Humble's standard types."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.serde import SerdeError
    from rosbags.typesys import Stores, get_typestore

    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:   # whatever a malformed file makes the library raise: one line for the user
        raise ConfigError(f"{path}: cannot read as a ROS bag ({_one_line(exc)})") from None
    try:
        yield reader
    except (AnyReaderError, SerdeError) as exc:
        raise ConfigError(f"{path}: cannot decode a message ({_one_line(exc)})") from None
    finally:
        reader.close()


def topic_list(topics: dict[str, TopicInfo]) -> str:
    """The bag's topics with their types and message counts, for one-line errors."""
    if not topics:
        return "the bag has no topics"
    items = [f"{name} ({info.msgtype}, {info.msgcount} message{'' if info.msgcount == 1 else 's'})"
             for name, info in sorted(topics.items())]
    return "the bag's topics: " + ", ".join(items)


def _stamp_ns(msg: Any, fallback_ns: int) -> int:
    """A header stamp in nanoseconds; the bag's receive time where the publisher left it zero."""
    stamp = msg.header.stamp
    ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return ns if ns > 0 else int(fallback_ns)


def _frame_name(name: str) -> str:
    return name.lstrip("/")    # ROS 1 frame ids may carry tf's old leading slash


# ----------------------------------------------------------------------------- messages

def _strided(data: np.ndarray, shape: tuple[int, int], dtype: np.dtype, offset: int, strides: tuple[int, int],
             what: str, where: str) -> np.ndarray:
    need = offset + (shape[0] - 1) * strides[0] + (shape[1] - 1) * strides[1] + dtype.itemsize
    if len(data) < need:
        raise ConfigError(f"{where}: {what} needs {need} bytes of data but the message has {len(data)}")
    return np.ndarray(shape, dtype=dtype, buffer=data, offset=offset, strides=strides)


def decode_cloud(msg: Any, where: str, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray | None, int]:
    """Points (N, 3, x ``scale``), normals (when the cloud has normal_x/y/z, finite and with every
    point) and the number of points in a PointCloud2, NaN and infinite points dropped."""
    fields = {f.name: f for f in msg.fields}
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise ConfigError(f"{where}: PointCloud2 without field(s) {', '.join(missing)} (fields: "
                          f"{', '.join(fields) or 'none'})")
    h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    if h * w == 0:
        raise ConfigError(f"{where}: empty PointCloud2 ({w} x {h} points)")
    if h == 1 and row == 0:
        row = w * step              # some publishers leave row_step 0 in an unorganised cloud
    if h > 1 and row < w * step:
        raise ConfigError(f"{where}: PointCloud2 row_step {row} is shorter than width {w} x point_step {step}")
    data = np.ascontiguousarray(np.frombuffer(memoryview(msg.data), dtype=np.uint8))
    order = ">" if msg.is_bigendian else "<"

    def column(name: str) -> np.ndarray:
        f = fields[name]
        code = POINT_FIELD_TYPES.get(int(f.datatype))
        if code is None:
            raise ConfigError(f"{where}: PointCloud2 field {name} has datatype {f.datatype}; x, y, z must be "
                              f"FLOAT32 (7) or FLOAT64 (8)")
        dt = np.dtype(order + code)
        if int(f.offset) + dt.itemsize > step:
            raise ConfigError(f"{where}: PointCloud2 field {name} at offset {f.offset} does not fit point_step {step}")
        return _strided(data, (h, w), dt, int(f.offset), (row, step), f"field {name}", where).astype(float).ravel()

    points = np.column_stack([column(c) for c in "xyz"])
    finite = np.all(np.isfinite(points), axis=1)
    normals = None
    if all(f"normal_{c}" in fields for c in "xyz"):
        normals = np.column_stack([column(f"normal_{c}") for c in "xyz"])[finite]
        if not np.all(np.isfinite(normals)):
            normals = None
    return points[finite] * scale, normals, h * w


def decode_depth(msg: Any, where: str) -> np.ndarray:
    """A depth Image in metres (float32, 0 = no reading): 16UC1/mono16 millimetres or 32FC1 metres."""
    enc = str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise ConfigError(f"{where}: image encoding {enc!r}: a depth image must be 16UC1 (millimetres) or "
                          f"32FC1 (metres)")
    code, unit = DEPTH_ENCODINGS[enc]
    dt = np.dtype((">" if msg.is_bigendian else "<") + code)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h * w == 0:
        raise ConfigError(f"{where}: empty image ({w} x {h} px)")
    if step < w * dt.itemsize:
        raise ConfigError(f"{where}: image step {step} is shorter than width {w} x {dt.itemsize} bytes")
    data = np.ascontiguousarray(np.frombuffer(memoryview(msg.data), dtype=np.uint8))
    z = _strided(data, (h, w), dt, 0, (step, dt.itemsize), "the image", where).astype(np.float64) * unit
    return np.where(np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)


def camera_info_intrinsics(msg: Any, where: str) -> Intrinsics:
    """The pinhole intrinsics of a CameraInfo (its K, width, height), checked as a recording's are:
    distortion must be zero (``d``) and K without skew."""
    k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=float).ravel()     # ROS 2 k, ROS 1 K
    d = np.asarray(msg.d if hasattr(msg, "d") else msg.D, dtype=float).ravel()
    if k.shape != (9,) or not np.all(np.isfinite(k)):
        raise ConfigError(f"{where}: CameraInfo K must be 9 finite numbers, got {k.tolist()}")
    if abs(k[1]) > 1e-9 * max(abs(k[0]), 1.0):
        raise ConfigError(f"{where}: CameraInfo K has skew {k[1]}: not modelled")
    if int(getattr(msg, "binning_x", 0)) > 1 or int(getattr(msg, "binning_y", 0)) > 1:
        raise ConfigError(f"{where}: CameraInfo binning {msg.binning_x} x {msg.binning_y}: publish unbinned images")
    data = {"width": int(msg.width), "height": int(msg.height), "fx": float(k[0]), "fy": float(k[4]),
            "cx": float(k[2]), "cy": float(k[5]), "coeffs": [float(v) for v in d]}
    return parse_intrinsics(data, Path("."), where)[0]


def transform_matrix(tf: Any, scale: float = 1.0) -> np.ndarray:
    """The 4x4 of a ``geometry_msgs/msg/Transform`` (quaternion [x, y, z, w]; translation x ``scale``)."""
    from scipy.spatial.transform import Rotation

    q = np.array([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w], dtype=float)
    norm = float(np.linalg.norm(q))
    if not np.all(np.isfinite(q)) or norm < 1e-9:
        raise ValueError(f"quaternion {q.tolist()} is not a rotation")
    t = np.eye(4)
    t[:3, :3] = Rotation.from_quat(q / norm).as_matrix()
    t[:3, 3] = np.array([tf.translation.x, tf.translation.y, tf.translation.z], dtype=float) * scale
    if not np.all(np.isfinite(t)):
        raise ValueError("translation not finite")
    return t


class TfTree:
    """TF as recorded: each child frame's parent and its transforms ``T_parent_child`` over time
    (static ones hold at every time); ``lookup`` composes a frame's chain up to its root."""

    def __init__(self) -> None:
        self.parent: dict[str, str] = {}
        self._samples: dict[str, list[tuple[int, np.ndarray]]] = {}
        self._static: dict[str, np.ndarray] = {}
        self._sorted: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def add(self, parent: str, child: str, stamp_ns: int, t: np.ndarray, static: bool, where: str) -> None:
        parent, child = _frame_name(parent), _frame_name(child)
        if self.parent.setdefault(child, parent) != parent:
            raise ConfigError(f"{where}: frame {child!r} has two parents, {self.parent[child]!r} and {parent!r}")
        if static:
            self._static[child] = t
        else:
            self._samples.setdefault(child, []).append((stamp_ns, t))
            self._sorted.pop(child, None)

    @property
    def frames(self) -> list[str]:
        return sorted(set(self.parent) | set(self.parent.values()))

    def _series(self, child: str) -> tuple[np.ndarray, np.ndarray]:
        if child not in self._sorted:
            samples = sorted(self._samples[child], key=lambda s: s[0])
            self._sorted[child] = (np.array([s[0] for s in samples], dtype=np.int64),
                                   np.array([s[1] for s in samples]))
        return self._sorted[child]

    def lookup(self, frame: str, stamp_ns: int) -> tuple[str, np.ndarray, float, str]:
        """(root frame, T_root_frame, the largest time gap (s) to a moving transform's nearest
        sample, that transform's "parent -> child")."""
        frame = _frame_name(frame)
        t = np.eye(4)
        gap, worst, seen = 0.0, "", {frame}
        while frame in self.parent:
            parent = self.parent[frame]
            if frame in self._samples:
                stamps, mats = self._series(frame)
                i = int(np.searchsorted(stamps, stamp_ns))
                j = min((k for k in (i - 1, i) if 0 <= k < len(stamps)), key=lambda k: abs(int(stamps[k]) - stamp_ns))
                step = abs(int(stamps[j]) - stamp_ns) * 1e-9
                if step >= gap:
                    gap, worst = step, f"{parent} -> {frame}"
                t = mats[j] @ t
            else:
                t = self._static[frame] @ t
            if parent in seen:
                raise ConfigError(f"TF frames form a loop through {parent!r}")
            seen.add(parent)
            frame = parent
        return frame, t, gap, worst


def read_tf(reader: AnyReader, topics: dict[str, TopicInfo], tf_topic: str, where: str, scale: float) -> TfTree:
    """Every transform on ``tf_topic`` and on /tf_static (when the bag has it: the fixed ones, such
    as a camera driver's link-to-optical-frame transforms)."""
    tree = TfTree()
    sources = [(tf_topic, tf_topic == TF_STATIC_TOPIC)]
    if TF_STATIC_TOPIC in topics and tf_topic != TF_STATIC_TOPIC:
        sources.append((TF_STATIC_TOPIC, True))
    for name, static in sources:
        info = topics[name]
        if info.msgtype not in TF_TYPES:
            raise ConfigError(f"{where}: {name} is {info.msgtype}, not tf2_msgs/msg/TFMessage; {topic_list(topics)}")
        for conn, ts, raw in reader.messages(connections=info.connections):
            for tr in reader.deserialize(raw, conn.msgtype).transforms:
                try:
                    mat = transform_matrix(tr.transform, scale)
                except ValueError as exc:
                    raise ConfigError(f"{where}: {name}: transform {tr.header.frame_id} -> {tr.child_frame_id}: "
                                      f"{exc}") from None
                tree.add(tr.header.frame_id, tr.child_frame_id, _stamp_ns(tr, ts), mat, static, f"{where}: {name}")
    return tree


# ----------------------------------------------------------------------------- topics

def _first(reader: AnyReader, info: TopicInfo) -> Any:
    for conn, _, raw in reader.messages(connections=info.connections):
        return reader.deserialize(raw, conn.msgtype)
    return None


def _last(reader: AnyReader, info: TopicInfo) -> Any:
    """The topic's last message (by bag time), the others read but not decoded."""
    last = deque(reader.messages(connections=info.connections), maxlen=1)
    if not last:
        return None
    conn, _, raw = last[0]
    return reader.deserialize(raw, conn.msgtype)


def choose_topic(reader: AnyReader, topics: dict[str, TopicInfo], topic: str | None, where: str) -> str:
    """``--topic`` when given (it must be a PointCloud2 or an Image with messages), else the bag's only
    PointCloud2 or depth Image topic (Image topics whose first message has a depth encoding)."""
    if topic is not None:
        if topic not in topics:
            raise ConfigError(f"{where}: no topic {topic} (--topic); {topic_list(topics)}")
        kind = topics[topic].msgtype
        if kind not in (CLOUD_TYPE, IMAGE_TYPE):
            raise ConfigError(f"{where}: --topic {topic} is {kind}; expected {CLOUD_TYPE} or a depth {IMAGE_TYPE}; "
                              f"{topic_list(topics)}")
        if topics[topic].msgcount == 0:
            raise ConfigError(f"{where}: --topic {topic} has no messages; {topic_list(topics)}")
        return topic
    found = [n for n, i in sorted(topics.items()) if i.msgtype == CLOUD_TYPE and i.msgcount > 0]
    for n, i in sorted(topics.items()):
        if i.msgtype == IMAGE_TYPE and i.msgcount > 0 and str(_first(reader, i).encoding) in DEPTH_ENCODINGS:
            found.append(n)
    if not found:
        raise ConfigError(f"{where}: no PointCloud2 or depth Image (16UC1, 32FC1) topic with messages; "
                          f"{topic_list(topics)}")
    if len(found) > 1:
        raise ConfigError(f"{where}: {len(found)} candidate topics ({', '.join(found)}): choose one with --topic; "
                          f"{topic_list(topics)}")
    return found[0]


def choose_info_topic(topics: dict[str, TopicInfo], image_topic: str, info_topic: str | None, where: str) -> str:
    """``--info-topic`` when given, else the image's sibling ``.../camera_info`` (ROS's convention),
    else the bag's only CameraInfo topic."""
    if info_topic is not None:
        if info_topic not in topics:
            raise ConfigError(f"{where}: no topic {info_topic} (--info-topic); {topic_list(topics)}")
        if topics[info_topic].msgtype != INFO_TYPE or topics[info_topic].msgcount == 0:
            raise ConfigError(f"{where}: --info-topic {info_topic} is {topics[info_topic].msgtype} with "
                              f"{topics[info_topic].msgcount} messages; expected {INFO_TYPE} messages; "
                              f"{topic_list(topics)}")
        return info_topic
    infos = [n for n, i in sorted(topics.items()) if i.msgtype == INFO_TYPE and i.msgcount > 0]
    sibling = image_topic.rsplit("/", 1)[0] + "/camera_info"
    if sibling in infos:
        return sibling
    if len(infos) == 1:
        return infos[0]
    problem = "no CameraInfo topic" if not infos else \
        f"{len(infos)} CameraInfo topics ({', '.join(infos)}) and none is {sibling}: choose one with --info-topic"
    raise ConfigError(f"{where}: the depth images on {image_topic} need their intrinsics: {problem}; "
                      f"{topic_list(topics)}")


# ----------------------------------------------------------------------------- inputs

def read_bag_cloud(reader: AnyReader, topics: dict[str, TopicInfo], topic: str, where: str, units: str) -> Cloud:
    """The last PointCloud2 on ``topic``, in metres, checked as a cloud file is."""
    points, normals, n_read = decode_cloud(_last(reader, topics[topic]), where, unit_scale(units))
    check_cloud(points, where, units, n_read)
    return Cloud(points, normals, n_read)


def read_bag_recording(reader: AnyReader, topics: dict[str, TopicInfo], path: Path, topic: str,
                       info_topic: str | None, tf_topic: str, units: str, max_frames: int | None) -> Recording:
    """Depth frames of ``topic`` (``max_frames`` of them, evenly spaced; None or 0: all), posed by TF
    in the root frame of the images' TF tree, with the CameraInfo's intrinsics."""
    where = str(path)
    scale = unit_scale(units)
    info_name = choose_info_topic(topics, topic, info_topic, where)
    if tf_topic not in topics:
        raise ConfigError(f"{where}: no topic {tf_topic} (--tf-topic) for the camera poses; {topic_list(topics)}")
    k = camera_info_intrinsics(_last(reader, topics[info_name]), f"{where}: {info_name}")
    tree = read_tf(reader, topics, tf_topic, where, scale)
    n = topics[topic].msgcount
    keep = set(range(n)) if not max_frames or n <= max_frames else \
        {int(i) for i in np.rint(np.linspace(0, n - 1, max_frames))}
    frames: list[DepthFrame] = []
    files: list[Path | str] = []
    root = None
    for i, (conn, ts, raw) in enumerate(reader.messages(connections=topics[topic].connections)):
        if i not in keep:
            continue
        at = f"{where}: {topic} message {i}"
        msg = reader.deserialize(raw, conn.msgtype)
        z = decode_depth(msg, at)
        if z.shape != (k.height, k.width):
            raise ConfigError(f"{at}: image is {z.shape[1]} x {z.shape[0]} px but {info_name} says "
                              f"{k.width} x {k.height}")
        if not np.any(z > 0):
            continue                # a camera's first frames can be empty; they carry nothing
        stamp = _stamp_ns(msg, ts)
        fid = _frame_name(str(msg.header.frame_id))
        if fid not in tree.parent:
            raise ConfigError(f"{at}: no transform on {tf_topic} or {TF_STATIC_TOPIC} reaches the image's frame "
                              f"{fid!r} (frames: {', '.join(tree.frames) or 'none'})")
        top, pose, gap, edge = tree.lookup(fid, stamp)
        if gap > MAX_TF_GAP_S:
            raise ConfigError(f"{at} (t = {stamp * 1e-9:.3f} s): the nearest {edge} transform on {tf_topic} is "
                              f"{gap:.3g} s away (at most {MAX_TF_GAP_S} s): the camera's pose is not known then")
        if root is not None and top != root:
            raise ConfigError(f"{at}: frame {fid!r} is under {top!r} but earlier images are under {root!r}")
        root = top
        frames.append(DepthFrame(z, k, pose))
        files.append(at)
    if not frames:
        raise ConfigError(f"{where}: {topic}: no depth image with valid pixels")
    return Recording(path, frames, files)


def read_bag(path: str | Path, units: str = "m", topic: str | None = None, info_topic: str | None = None,
             tf_topic: str | None = None, max_frames: int | None = MAX_FRAMES) -> tuple[Cloud | Recording, str]:
    """A bag's cloud (a PointCloud2 topic) or recording (a depth Image topic), and the topic read;
    ConfigError (one line, listing the bag's topics where a topic is missing or ambiguous)."""
    path = Path(path)
    unit_scale(units)
    if not path.exists():
        raise ConfigError(f"{path}: no such file or folder")
    with open_bag(path) as reader:
        topics = reader.topics
        name = choose_topic(reader, topics, topic, str(path))
        if topics[name].msgtype == CLOUD_TYPE:
            return read_bag_cloud(reader, topics, name, f"{path} {name}", units), name
        return read_bag_recording(reader, topics, path, name, info_topic, tf_topic or "/tf", units, max_frames), name
