"""``mushroom-harvest detect`` on ROS bags (``perception/rosbag.py``).

Bags are written with ``rosbags``' own writers (ROS 2 sqlite3 and MCAP, ROS 1), the messages
serialised with its type stores, from generated beds rendered by the simulated camera: a
PointCloud2 must give the detections the same cloud gives from a .ply, depth Images with
CameraInfo and TF the detections (and the frames) the same recording gives from a folder."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

from mushroom_harvest.config import ConfigError
from mushroom_harvest.perception import PerceptionConfig
from mushroom_harvest.perception.bedframe import apply, invert
from mushroom_harvest.perception.camera import DepthFrame
from mushroom_harvest.perception.detect import DetectResult, detect, detect_cmd
from mushroom_harvest.perception.inputs import Cloud, Recording, read_recording, write_cloud, write_recording
from mushroom_harvest.perception.rosbag import decode_cloud, is_bag, read_bag
from mushroom_harvest.perception.synthetic import moved_frames, moved_spec, random_rigid, raw_cloud, record_scene
from mushroom_harvest.scene import Scene, generate_bed

ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
# rosbags' Noetic store lacks tf2_msgs: registered from its .msg, as a ROS 1 bag's definition reads
ROS1.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
CLOUD, IMAGE, INFO, TF = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo",
                          "tf2_msgs/msg/TFMessage")
T0_NS = 1_700_000_000_000_000_000          # the bags' first stamp


class Bag:
    """A bag being written with rosbags: ROS 2 (sqlite3 or MCAP, CDR) or ROS 1; ``msg`` builds a
    message of the bag's type store from keyword fields (a header from ``stamp`` and ``frame``)."""

    def __init__(self, path: Path, kind: str = "sqlite3") -> None:
        self.ros1 = kind == "ros1"
        self.store = ROS1 if self.ros1 else ROS2
        if self.ros1:
            self.writer: Any = Writer1(path)
        else:
            plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer2(path, version=9, storage_plugin=plugin)
        self.conns: dict[str, Any] = {}

    def __enter__(self) -> Bag:
        self.writer.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.writer.close()

    def header(self, stamp_ns: int, frame: str) -> Any:
        stamp = self.store.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        extra = {"seq": 0} if self.ros1 else {}
        return self.store.types["std_msgs/msg/Header"](**extra, stamp=stamp, frame_id=frame)

    def write(self, topic: str, msgtype: str, msg: Any, t_ns: int) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.store)
        data = self.store.serialize_ros1(msg, msgtype) if self.ros1 else self.store.serialize_cdr(msg, msgtype)
        self.writer.write(self.conns[topic], t_ns, data)

    def cloud(self, points: np.ndarray, stamp_ns: int, frame: str = "camera_depth_optical_frame", code: str = "f4",
              big: bool = False, width: int | None = None, row_pad: int = 0) -> Any:
        """A PointCloud2 laid out as PCL's PointXYZRGB (x, y, z, rgb, padding to 32 bytes; 48 for
        float64), organised ``width`` wide (NaN points filling the last row) with ``row_pad`` bytes
        after each row."""
        n = len(points)
        width = width or n
        height = -(-n // width)
        full = np.full((height * width, 3), np.nan)
        full[:n] = points
        size = np.dtype(code).itemsize
        step = 32 if size == 4 else 48
        order = ">" if big else "<"
        dt = np.dtype({"names": ["x", "y", "z", "rgb"], "formats": [order + code] * 3 + [order + "f4"],
                       "offsets": [0, size, 2 * size, 4 * size], "itemsize": step})
        rows = np.zeros(height * width, dtype=dt)
        for i, c in enumerate("xyz"):
            rows[c] = full[:, i]
        rows["rgb"] = 1.5
        raw = np.frombuffer(rows.tobytes(), dtype=np.uint8).reshape(height, width * step)
        raw = np.hstack([raw, np.full((height, row_pad), 0xAB, dtype=np.uint8)])
        field = self.store.types["sensor_msgs/msg/PointField"]
        kind = 7 if code == "f4" else 8
        fields = [field(name=c, offset=o, datatype=kind, count=1) for c, o in zip("xyz", (0, size, 2 * size),
                                                                                  strict=True)]
        fields.append(field(name="rgb", offset=4 * size, datatype=7, count=1))
        return self.store.types[CLOUD](header=self.header(stamp_ns, frame), height=height, width=width,
                                       fields=fields, is_bigendian=big, point_step=step,
                                       row_step=width * step + row_pad, data=raw.ravel(), is_dense=False)

    def depth(self, z_m: np.ndarray, stamp_ns: int, frame: str, encoding: str = "16UC1") -> Any:
        if encoding == "16UC1":
            pix = np.clip(np.rint(z_m.astype(np.float64) / 0.001), 0, 65535).astype("<u2")
        elif encoding == "32FC1":
            pix = np.where(z_m > 0, z_m, np.nan).astype("<f4")     # NaN = no reading, as drivers publish
        else:                                                      # a colour image
            pix = np.zeros((*z_m.shape, 3), dtype=np.uint8)
        h, w = z_m.shape
        return self.store.types[IMAGE](header=self.header(stamp_ns, frame), height=h, width=w, encoding=encoding,
                                       is_bigendian=False, step=pix.nbytes // h,
                                       data=np.frombuffer(pix.tobytes(), dtype=np.uint8))

    def info(self, k: Any, stamp_ns: int, frame: str) -> Any:
        kk = np.array([k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0])
        roi = self.store.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                                   do_rectify=False)
        arrays = {"D": np.zeros(5), "K": kk, "R": np.eye(3).ravel(), "P": np.zeros(12)}
        if not self.ros1:
            arrays = {key.lower(): v for key, v in arrays.items()}
        return self.store.types[INFO](header=self.header(stamp_ns, frame), height=k.height, width=k.width,
                                      distortion_model="plumb_bob", **arrays, binning_x=0, binning_y=0, roi=roi)

    def tf(self, items: list[tuple[str, str, np.ndarray]], stamp_ns: int) -> Any:
        """A TFMessage of ``(parent, child, T_parent_child)``, quaternions [x, y, z, w]."""
        ty = self.store.types
        out = []
        for parent, child, t in items:
            q = Rotation.from_matrix(t[:3, :3]).as_quat()
            tr = ty["geometry_msgs/msg/Transform"](translation=ty["geometry_msgs/msg/Vector3"](x=t[0, 3], y=t[1, 3],
                                                                                              z=t[2, 3]),
                                                   rotation=ty["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2],
                                                                                              w=q[3]))
            out.append(ty["geometry_msgs/msg/TransformStamped"](header=self.header(stamp_ns, parent),
                                                                child_frame_id=child, transform=tr))
        return ty[TF](transforms=out)


# ----------------------------------------------------------------------------- ground truth

def _matched(dets: list, scene: Scene, t: np.ndarray) -> tuple[float, list[float]]:
    """Recall and apex errors (mm) of input-frame detections against the truth moved by ``t``."""
    apex = np.array([d.apex for d in dets])
    hit, errs = 0, []
    for m in (moved_spec(m, t) for m in scene.mushrooms):
        dist = np.linalg.norm(apex - m.apex, axis=1)
        if dist.min() < 0.015:
            hit += 1
            errs.append(1e3 * float(dist.min()))
    return hit / len(scene.mushrooms), errs


def _same_detections(a: DetectResult, b: DetectResult, tol_m: float) -> None:
    """As many detections, each within ``tol_m`` (apex, cap diameter; axis within 50 ``tol_m``
    rad) of the other's nearest."""
    assert len(a.detections_input) == len(b.detections_input) > 0
    others = np.array([y.apex for y in b.detections_input])
    for x in a.detections_input:
        y = b.detections_input[int(np.argmin(np.linalg.norm(others - x.apex, axis=1)))]
        assert np.abs(x.apex - y.apex).max() <= tol_m
        assert np.abs(x.axis - y.axis).max() <= 50 * tol_m
        assert abs(x.cap_diameter - y.cap_diameter) <= tol_m


@pytest.fixture(scope="module")
def bed_cloud(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A generated bed's registered 3-view cloud (every second pixel) in a random frame, float32
    values, with the .ply path's detections of it."""
    scene = generate_bed(5, 61)
    frames = record_scene(scene, PerceptionConfig(), 61, views=3)
    t = random_rigid(np.random.default_rng(61), 1.0)
    points = apply(t, raw_cloud(frames, stride=2, registered=True)).astype(np.float32).astype(np.float64)
    ply = tmp_path_factory.mktemp("ply") / "bed.ply"
    write_cloud(ply, points)
    return {"scene": scene, "t": t, "points": points, "ply": detect(ply)}


@pytest.fixture(scope="module")
def bed_recording() -> dict[str, Any]:
    """A generated bed's 4 depth frames (camera noise, kinematic pose errors) in a random frame."""
    scene = generate_bed(5, 62)
    frames = record_scene(scene, PerceptionConfig(), 62, views=4)
    t = random_rigid(np.random.default_rng(62), 1.0)
    return {"scene": scene, "t": t, "frames": moved_frames(frames, t)}


# ----------------------------------------------------------------------------- point clouds

def test_ros2_pointcloud2_gives_the_detections_of_the_same_ply(tmp_path: Path, bed_cloud: dict[str, Any]) -> None:
    """A ROS 2 sqlite3 bag as a RealSense driver's would be: an earlier cloud (a decoy: the last
    message counts), NaN points, an rgb field, colour images and TF beside it. The only PointCloud2
    is found without --topic and gives the .ply's detections."""
    pts = bed_cloud["points"]
    at = np.sort(np.random.default_rng(0).choice(len(pts), 2000, replace=False))
    with_nan = np.insert(pts, at, np.nan, axis=0)        # 2000 no-reading points among them
    bag_path = tmp_path / "bag"
    with Bag(bag_path) as bag:
        bag.write("/camera/depth/color/points", CLOUD, bag.cloud(pts[:5000] + 0.05, T0_NS), T0_NS)
        bag.write("/camera/color/image_raw", IMAGE, bag.depth(np.zeros((4, 6)), T0_NS, "c", "rgb8"), T0_NS)
        bag.write("/tf", TF, bag.tf([("world", "camera_link", np.eye(4))], T0_NS), T0_NS)
        bag.write("/camera/depth/color/points", CLOUD, bag.cloud(with_nan, T0_NS + 10**8), T0_NS + 10**8)
    assert is_bag(bag_path) and (bag_path / "bag.db3").is_file()
    result = detect(bag_path)
    assert result.kind == "cloud" and result.n_read == len(pts) + 2000
    _same_detections(result, bed_cloud["ply"], 1e-9)
    recall, apex = _matched(result.detections_input, bed_cloud["scene"], bed_cloud["t"])
    assert recall == 1.0 and len(result.detections) == len(bed_cloud["scene"].mushrooms)
    assert np.median(apex) <= 2.0
    out = tmp_path / "out"                       # the command, on the storage file alone, with --topic
    res = CliRunner().invoke(detect_cmd, [str(bag_path / "bag.db3"), "--topic", "/camera/depth/color/points",
                                          "--out", str(out), "--no-plot"])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "detections.json").read_text())
    assert doc["input"] == str(bag_path / "bag.db3") and doc["processing"]["kind"] == "cloud"
    assert np.allclose([d["apex"] for d in doc["mushrooms"]], [d.apex for d in result.detections_input], atol=1e-8)


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_ros1_and_mcap_pointcloud2(tmp_path: Path, bed_cloud: dict[str, Any], kind: str) -> None:
    """A ROS 1 .bag with a big-endian float64 organised cloud (padded rows, NaN filling), and a ROS 2
    MCAP bag read through its folder: the .ply's detections."""
    pts = bed_cloud["points"]
    path = tmp_path / ("bed.bag" if kind == "ros1" else "bed_mcap")
    with Bag(path, kind) as bag:
        msg = bag.cloud(pts, T0_NS, code="f8", big=True, width=640, row_pad=12) if kind == "ros1" else \
            bag.cloud(pts, T0_NS)
        bag.write("/points", CLOUD, msg, T0_NS)
    cloud, topic = read_bag(path)
    assert isinstance(cloud, Cloud) and topic == "/points"
    assert np.array_equal(cloud.points, pts)                 # every point, in order, NaN padding dropped
    if kind == "mcap":
        assert is_bag(path) and len(list(path.glob("*.mcap"))) == 1
        assert np.array_equal(read_bag(next(path.glob("*.mcap")))[0].points, pts)  # the .mcap file alone
    _same_detections(detect(path), bed_cloud["ply"], 1e-9)


def test_decode_cloud_reads_normals_and_refuses_integer_coordinates() -> None:
    bag = Bag.__new__(Bag)
    bag.ros1, bag.store = False, ROS2
    pts = np.array([[0.1, 0.2, 0.3], [np.nan, 0.0, 0.0], [0.4, 0.5, 0.6]])
    msg = bag.cloud(pts, T0_NS)
    field = ROS2.types["sensor_msgs/msg/PointField"]
    msg.fields[3] = field(name="normal_x", offset=16, datatype=7, count=1)      # rgb's bytes as normals, 1.5
    msg.fields += [field(name="normal_y", offset=16, datatype=7, count=1),
                   field(name="normal_z", offset=16, datatype=7, count=1)]
    got, normals, n = decode_cloud(msg, "here", scale=0.001)
    assert n == 3 and np.allclose(got, 0.001 * pts[[0, 2]], atol=1e-12) and np.allclose(normals, 1.5)
    msg.fields[0] = field(name="x", offset=0, datatype=5, count=1)               # INT32
    with pytest.raises(ConfigError, match="FLOAT32"):
        decode_cloud(msg, "here")


# ----------------------------------------------------------------------------- recordings

def _write_recording_bag(path: Path, frames: list[DepthFrame], kind: str = "sqlite3", encoding: str = "16UC1",
                         slash: str = "") -> None:
    """Depth images (stamped 0.5 s apart, received 15 ms later), their CameraInfo, a colour camera
    with other intrinsics, and TF as a robot publishes it: world -> base_link on /tf_static, the
    arm's base_link -> tool0 on /tf at each image's stamp and, as decoys, 20 ms after it and
    between images (other poses), tool0 -> the optical frame (a hand-eye calibration) on /tf_static."""
    from dataclasses import replace

    rng = np.random.default_rng(3)
    t_world_base = random_rigid(rng, 0.5)
    t_tool_cam = random_rigid(rng, 0.1)
    k = frames[0].intrinsics
    cam = f"{slash}camera_depth_optical_frame"
    with Bag(path, kind) as bag:
        static = bag.tf([(f"{slash}world", f"{slash}base_link", t_world_base), (f"{slash}tool0", cam, t_tool_cam)],
                        T0_NS)
        bag.write("/tf_static", TF, static, T0_NS)
        bag.write("/camera/color/camera_info", INFO, bag.info(replace(k, fx=600.0, fy=600.0), T0_NS, "color"), T0_NS)
        for i, f in enumerate(frames):
            stamp = T0_NS + (i + 1) * 500_000_000
            t_base_tool = invert(t_world_base) @ f.pose @ invert(t_tool_cam)
            off = np.eye(4)
            off[:3, 3] = [0.03, -0.02, 0.04]
            for dt, extra in ((-250_000_000, off), (0, np.eye(4)), (20_000_000, off)):
                bag.write("/tf", TF, bag.tf([(f"{slash}base_link", f"{slash}tool0", t_base_tool @ extra),
                                             ("world", "unrelated", off)], stamp + dt), stamp + dt)
            bag.write("/camera/depth/camera_info", INFO, bag.info(k, stamp, cam), stamp + 15_000_000)
            bag.write("/camera/depth/image_rect_raw", IMAGE, bag.depth(f.depth_m, stamp, cam, encoding),
                      stamp + 15_000_000)
            bag.write("/camera/color/image_raw", IMAGE, bag.depth(f.depth_m[:8, :8], stamp, "color", "rgb8"),
                      stamp + 15_000_000)


def _same_frames(a: Recording, b: Recording, depth_tol: float) -> None:
    assert len(a.frames) == len(b.frames)
    for x, y in zip(a.frames, b.frames, strict=True):
        assert x.intrinsics == y.intrinsics
        assert np.allclose(x.pose, y.pose, atol=1e-9)
        assert np.abs(x.depth_m - y.depth_m).max() <= depth_tol


def test_ros2_depth_images_with_tf_give_the_folder_recordings_detections(tmp_path: Path,
                                                                        bed_recording: dict[str, Any]) -> None:
    """16UC1 depth + CameraInfo + /tf (and /tf_static) in a ROS 2 sqlite3 bag: the same frames as the
    recording folder (poses composed through TF at the images' stamps, the sibling camera_info
    chosen), and through ICP and TSDF the folder's detections, meeting scan's apex threshold.
    Detections are compared within 1 mm, not exactly: poses that went through TF's quaternions
    differ from the folder's in the last bits, and the later steps can make that 0.4 mm for the
    same 4 frames, and 1.6 mm for 3 (measured when Open3D's ICP also ran on its threads, which
    added its own last-bit differences; ``perception.scan.one_thread``)."""
    frames = bed_recording["frames"]
    folder = tmp_path / "rec"
    write_recording(folder, frames)
    bag_path = tmp_path / "bag"
    _write_recording_bag(bag_path, frames)
    rec, topic = read_bag(bag_path)
    assert isinstance(rec, Recording) and topic == "/camera/depth/image_rect_raw"
    _same_frames(rec, read_recording(folder), 0.0)
    assert "message 2" in str(rec.files[2])
    result = detect(bag_path)
    assert result.kind == "recording"
    _same_detections(result, detect(folder), 1e-3)
    recall, apex = _matched(result.detections_input, bed_recording["scene"], bed_recording["t"])
    assert recall == 1.0 and np.median(apex) <= 2.0
    two, _ = read_bag(bag_path, max_frames=2)          # evenly spaced: the first and the last
    assert len(two.frames) == 2 and np.array_equal(two.frames[1].depth_m, rec.frames[-1].depth_m)


@pytest.mark.parametrize("kind", ["mcap", "ros1"])
def test_mcap_32fc1_and_ros1_depth_recordings_read_as_the_folder(tmp_path: Path, bed_recording: dict[str, Any],
                                                                kind: str) -> None:
    """32FC1 depth (NaN = no reading) in a ROS 2 MCAP bag, and 16UC1 in a ROS 1 bag with tf's old
    leading slashes in the frame ids: the folder's frames."""
    frames = bed_recording["frames"]
    folder = tmp_path / "rec"
    write_recording(folder, frames)
    path = tmp_path / ("bed.bag" if kind == "ros1" else "bed")
    _write_recording_bag(path, frames, kind, "32FC1" if kind == "mcap" else "16UC1", "/" if kind == "ros1" else "")
    rec, _ = read_bag(path, units="m")
    _same_frames(rec, read_recording(folder), 1e-6)


# ----------------------------------------------------------------------------- errors

def _tiny_cloud_bag(path: Path, topics: list[str]) -> None:
    with Bag(path) as bag:
        for name in topics:
            bag.write(name, CLOUD, bag.cloud(np.random.default_rng(0).uniform(0, 0.2, (200, 3)), T0_NS), T0_NS)
        bag.write("/tf", TF, bag.tf([("world", "camera", np.eye(4))], T0_NS), T0_NS)


def test_an_ambiguous_bag_is_a_one_line_error_listing_its_topics(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """Two PointCloud2 topics and no --topic: exit code 2 and one line naming both with their types."""
    from mushroom_harvest.cli import main

    _tiny_cloud_bag(tmp_path / "bag", ["/front/points", "/rear/points"])
    monkeypatch.setattr(sys, "argv", ["mushroom-harvest", "detect", str(tmp_path / "bag"), "--out",
                                      str(tmp_path / "out")])
    with pytest.raises(SystemExit) as info:
        main()
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:")
    assert "2 candidate topics" in err and "--topic" in err
    for text in ("/front/points (sensor_msgs/msg/PointCloud2, 1 message)",
                 "/rear/points (sensor_msgs/msg/PointCloud2, 1 message)", "/tf (tf2_msgs/msg/TFMessage"):
        assert text in err


def test_missing_topics_and_bag_only_options_are_one_line_errors(tmp_path: Path) -> None:
    bag_path = tmp_path / "bag"
    _tiny_cloud_bag(bag_path, ["/front/points"])
    cases = [({"topic": "/camera/points"}, "no topic /camera/points (--topic); the bag's topics: /front/points "
                                           "(sensor_msgs/msg/PointCloud2, 1 message), /tf (tf2_msgs/msg/TFMessage"),
             ({"topic": "/tf"}, "--topic /tf is tf2_msgs/msg/TFMessage; expected")]
    for kwargs, text in cases:
        with pytest.raises(ConfigError) as info:
            detect(bag_path, **kwargs)
        assert text in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(ConfigError, match="apply to ROS bags only"):
        detect(tmp_path / "bed.ply", topic="/points")
    (tmp_path / "junk.bag").write_bytes(b"not a bag")
    with pytest.raises(ConfigError, match="cannot read as a ROS bag"):
        detect(tmp_path / "junk.bag")


def test_depth_bag_errors_name_what_is_missing(tmp_path: Path, bed_recording: dict[str, Any]) -> None:
    """A missing --tf-topic or --info-topic, and images whose nearest camera transform is too far in
    time, are one line each."""
    frames = bed_recording["frames"][:2]
    bag_path = tmp_path / "bag"
    _write_recording_bag(bag_path, frames)
    for kwargs, text in [({"tf_topic": "/robot/tf"}, "no topic /robot/tf (--tf-topic)"),
                         ({"info_topic": "/depth/info"}, "no topic /depth/info (--info-topic)")]:
        with pytest.raises(ConfigError, match=text.replace("(", r"\(").replace(")", r"\)")) as info:
            read_bag(bag_path, **kwargs)
        assert "/camera/depth/image_rect_raw (sensor_msgs/msg/Image, 2 messages)" in str(info.value)
    late = tmp_path / "late"
    with Bag(late) as bag:
        k = frames[0].intrinsics
        bag.write("/tf", TF, bag.tf([("world", "cam", frames[0].pose)], T0_NS), T0_NS)
        bag.write("/depth/camera_info", INFO, bag.info(k, T0_NS, "cam"), T0_NS)
        bag.write("/depth/image", IMAGE, bag.depth(frames[0].depth_m, T0_NS + 2 * 10**9, "cam"), T0_NS + 2 * 10**9)
    with pytest.raises(ConfigError, match=r"/depth/image message 0 \(t = .*the nearest world -> cam transform on "
                                          r"/tf is 2 s away"):
        read_bag(late)
