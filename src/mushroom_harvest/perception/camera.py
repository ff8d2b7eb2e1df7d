"""Depth cameras: the ``Camera`` interface, a simulated RealSense-class camera, its noise model.

Frames and poses: a camera pose is ``T_world_camera`` (4x4), the camera frame in OpenCV's optical
convention (x right, y down, z forward along the line of sight). Depth images are metric z-depth
along the optical axis (m, float32), 0 where the camera has no reading.

A real camera implements ``Camera`` (``intrinsics`` and ``capture(pose)``); the rest of the stage
only sees ``DepthFrame`` values. The simulated camera renders a ``BedSim`` headless with PyBullet's
TinyRenderer, converts the OpenGL depth buffer to metric depth, and adds the noise of an active
stereo camera. Its segmentation mask is kept on the frame for evaluation only: nothing downstream
of the camera reads it.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..sim.bullet import World
from ..sim.world import BedSim
from . import CameraConfig, NoiseConfig, PerceptionConfig


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics, OpenCV convention: pixel (u, v) has its centre at integer coordinates,
    ``u = fx X / Z + cx``, ``v = fy Y / Z + cy``."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def of(cfg: CameraConfig) -> Intrinsics:
        return Intrinsics(cfg.width_px, cfg.height_px, cfg.fx_px, cfg.fy_px, cfg.cx_px, cfg.cy_px)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class DepthFrame:
    """One depth image and the pose it was taken from.

    ``pose`` is what the robot reports (forward kinematics, with its error); ``true_pose`` and
    ``segmentation`` (body id per pixel, -1 background) exist only in simulation, for evaluation.
    ``color``: the RGB image registered to the depth (an RGB-D camera's aligned colour stream),
    when the camera has one."""

    depth_m: np.ndarray              # (H, W) float32, 0 = no reading
    intrinsics: Intrinsics
    pose: np.ndarray                 # (4, 4) T_world_camera as known
    true_pose: np.ndarray | None = None
    segmentation: np.ndarray | None = None
    color: np.ndarray | None = None  # (H, W, 3) uint8, pixel for pixel with depth_m

    def points_camera(self, stride: int = 1) -> np.ndarray:
        """Back-projected valid pixels in the camera frame, (N, 3)."""
        k = self.intrinsics
        z = self.depth_m[::stride, ::stride]
        v, u = np.nonzero(z > 0)
        zz = z[v, u].astype(float)
        u, v = u * stride, v * stride
        return np.column_stack([(u - k.cx) / k.fx * zz, (v - k.cy) / k.fy * zz, zz])

    def points_world(self, stride: int = 1, pose: np.ndarray | None = None) -> np.ndarray:
        """Valid pixels in the world frame through ``pose`` (default: the known pose), (N, 3)."""
        t = self.pose if pose is None else pose
        p = self.points_camera(stride)
        return p @ t[:3, :3].T + t[:3, 3]


class Camera(abc.ABC):
    """What perception needs from a depth camera, real or simulated."""

    intrinsics: Intrinsics

    @abc.abstractmethod
    def capture(self, pose: np.ndarray) -> DepthFrame:
        """A depth frame taken with the camera at ``pose`` (T_world_camera, 4x4)."""


# ----------------------------------------------------------------------------- OpenGL matrices

#: OpenCV optical frame -> OpenGL camera frame (y up, looking along -z).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


#: Where TinyRenderer samples pixel (u, v), as an offset from the pixel's index in image
#: coordinates: x_ndc = 2 (u + sx) / W - 1, y_ndc = 1 - 2 (v + sy) / H. Measured here (a box edge
#: against its projection, tests/test_perception.py): (0, 1), not OpenGL's pixel centres (0.5, 0.5).
TINY_RENDERER_SAMPLE = (0.0, 1.0)


def projection_matrix(k: Intrinsics, near_m: float, far_m: float,
                      sample: tuple[float, float] = TINY_RENDERER_SAMPLE) -> np.ndarray:
    """OpenGL projection (row-major 4x4) whose rendered image is exactly the pinhole ``k``.

    A point at pinhole pixel ``u = fx X / Z + cx`` must land where the renderer samples pixel u,
    ``x_ndc = 2 (u + sx) / W - 1``, so ``x_ndc = (2 fx / W) X / Z + 2 (cx + sx) / W - 1`` (and the same
    for y with the image flipped: row 0 is the top, NDC y = +1). Depth row: the standard
    perspective z mapping between ``near_m`` and ``far_m``."""
    w, h, n, f = k.width, k.height, near_m, far_m
    sx, sy = sample
    return np.array([
        [2.0 * k.fx / w, 0.0, 1.0 - 2.0 * (k.cx + sx) / w, 0.0],
        [0.0, 2.0 * k.fy / h, 2.0 * (k.cy + sy) / h - 1.0, 0.0],
        [0.0, 0.0, -(f + n) / (f - n), -2.0 * f * n / (f - n)],
        [0.0, 0.0, -1.0, 0.0]])


def view_matrix(pose: np.ndarray) -> np.ndarray:
    """OpenGL view matrix (row-major 4x4, world -> GL camera) of a camera at ``pose``."""
    return _CV_TO_GL @ np.linalg.inv(pose)


def depth_from_buffer(buffer: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Metric z-depth from an OpenGL depth buffer value ``d`` in [0, 1].

    NDC depth ``z_n = 2 d - 1`` inverts the projection's depth row to
    ``z = 2 f n / (f + n - z_n (f - n)) = f n / (f - (f - n) d)``."""
    d = np.asarray(buffer, dtype=np.float64)
    return (far_m * near_m / (far_m - (far_m - near_m) * d)).astype(np.float32)


# ----------------------------------------------------------------------------- noise model

def stereo_sigma_m(z_m: np.ndarray, fx_px: float, cfg: NoiseConfig) -> np.ndarray:
    """Depth noise std of a stereo camera: ``sigma_z = z^2 sigma_d / (f b)`` (NoiseConfig)."""
    return np.asarray(z_m) ** 2 * cfg.subpixel_px / (fx_px * cfg.baseline_m)


def discontinuities(depth_m: np.ndarray, threshold_m: float) -> np.ndarray:
    """Pixels whose depth jumps by more than ``threshold_m`` to a 4-neighbour, or that border a
    pixel without a reading."""
    z = depth_m
    valid = z > 0
    edge = np.zeros(z.shape, dtype=bool)
    for axis in (0, 1):
        dz = np.abs(np.diff(z, axis=axis))
        both = np.logical_and(np.take(valid, range(1, z.shape[axis]), axis=axis),
                              np.take(valid, range(z.shape[axis] - 1), axis=axis))
        jump = (dz > threshold_m) & both
        border = np.logical_xor(np.take(valid, range(1, z.shape[axis]), axis=axis),
                                np.take(valid, range(z.shape[axis] - 1), axis=axis))
        mark = jump | border
        if axis == 0:
            edge[1:, :] |= mark
            edge[:-1, :] |= mark
        else:
            edge[:, 1:] |= mark
            edge[:, :-1] |= mark
    return edge & valid


def add_color_noise(rgb: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """A noisy copy of an RGB image (uint8): Gaussian noise of std ``sigma`` (0-1 scale) per pixel
    and channel, a colour sensor's read and shot noise lumped together, rounded back to 8 bits."""
    if sigma <= 0:
        return rgb.copy()
    noisy = rgb.astype(np.float64) + rng.standard_normal(rgb.shape) * (255.0 * sigma)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def add_depth_noise(depth_m: np.ndarray, fx_px: float, cfg: NoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """A noisy copy of a clean depth image (0 = no reading stays 0).

    In order: dropout at depth discontinuities (found on the clean image, widened by
    ``edge_width_px``, each pixel lost with probability ``edge_dropout``); Gaussian noise with the
    stereo std ``z^2 sigma_d / (f b)``; quantisation to ``depth_unit_m``; random missing pixels."""
    if cfg.model == "none":
        return depth_m.copy()
    z = depth_m.astype(np.float64)
    valid = z > 0
    edge = discontinuities(depth_m, cfg.edge_threshold_m)
    if cfg.edge_width_px > 1:
        edge = ndimage.binary_dilation(edge, iterations=cfg.edge_width_px - 1) & valid
    noisy = z + rng.standard_normal(z.shape) * stereo_sigma_m(z, fx_px, cfg)
    if cfg.depth_unit_m > 0:
        noisy = np.round(noisy / cfg.depth_unit_m) * cfg.depth_unit_m
    drop = (edge & (rng.random(z.shape) < cfg.edge_dropout)) | (rng.random(z.shape) < cfg.missing_rate)
    noisy[~valid | drop | (noisy <= 0)] = 0.0
    return noisy.astype(np.float32)


# ----------------------------------------------------------------------------- simulated camera

class SimulatedDepthCamera(Camera):
    """A RealSense-class depth camera in the simulated "real world" (a ``BedSim`` or a ``World``).

    Renders headless with PyBullet's TinyRenderer (no display, no GPU), depth and the registered
    colour image (the bed's colours, ``sim/appearance.py``, under the renderer's lighting). ``seed``
    drives the noise: the same seed and the same capture sequence give the same frames. The
    colour noise has a stream of its own, so the depth noise is what it was without colour."""

    def __init__(self, scene: BedSim | World, cfg: PerceptionConfig | None = None,
                 seed: int | np.random.SeedSequence = 0) -> None:
        self.cfg = cfg or PerceptionConfig()
        self.world = scene.world if isinstance(scene, BedSim) else scene
        self.intrinsics = Intrinsics.of(self.cfg.camera)
        c = self.cfg.camera
        self._projection = projection_matrix(self.intrinsics, c.near_m, c.far_m).T.flatten().tolist()
        self.reseed(seed)

    def reseed(self, seed: int | np.random.SeedSequence) -> None:
        """Start the noise streams again from ``seed`` (a harvest seeds each pass's scan on its own,
        so that a resumed run scans as the uninterrupted one would have)."""
        self.rng = np.random.default_rng(seed)
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        self.color_rng = np.random.default_rng(np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, 0xC0)))

    def _render(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c, k = self.cfg.camera, self.intrinsics
        view = view_matrix(np.asarray(pose, dtype=float)).T.flatten().tolist()
        rgb, buffer, seg = self.world.render(k.width, k.height, view, self._projection)
        depth = depth_from_buffer(buffer, c.near_m, c.far_m)
        depth[(depth < c.min_depth_m) | (depth > c.max_depth_m) | (seg < 0)] = 0.0
        return depth, seg, rgb

    def render_clean(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free metric depth (0 outside the valid range) and the segmentation mask."""
        depth, seg, _ = self._render(pose)
        return depth, seg

    def capture(self, pose: np.ndarray) -> DepthFrame:
        pose = np.asarray(pose, dtype=float)
        depth, seg, rgb = self._render(pose)
        noisy = add_depth_noise(depth, self.intrinsics.fx, self.cfg.noise, self.rng)
        color = add_color_noise(rgb, self.cfg.noise.color_sigma if self.cfg.noise.model != "none" else 0.0,
                                self.color_rng)
        return DepthFrame(noisy, self.intrinsics, pose, true_pose=pose.copy(), segmentation=seg, color=color)
