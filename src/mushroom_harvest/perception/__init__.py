"""Perception, Algorithm 1 lines 2-4: depth images from several poses, ICP + TSDF fusion, and the
pose of every mushroom.

Stages (each a module, joined by small values):

- ``camera``: the ``Camera`` interface and a simulated D435/D405-class depth camera with a stereo
  noise model (``SimulatedDepthCamera``), producing ``DepthFrame`` values;
- ``scan``: camera poses on an arc over the bed, the kinematic pose-error model, ICP refinement;
- ``fusion``: Open3D TSDF integration (a 40^3 grid of a 30 cm cube for VGN, a finer one for the
  point cloud) and point-cloud extraction;
- ``estimate``: casing plane removal, instance separation, per-cap model fit (``Detection``);
- ``metrics``: detections against ground truth; ``commands``: ``mushroom-harvest scan``;
- ``inputs``, ``bedframe``, ``detect``: ``mushroom-harvest detect`` on a user's own point clouds and
  depth recordings (readers, the casing plane and up direction from the data, the pipeline).

The parameters are ``PerceptionConfig`` below (sections camera, noise, scan, fusion, estimate, detect), kept
here rather than in ``config.py`` while the stage settles; ``PerceptionConfig.from_dict`` validates
them like every other section (``mushroom_harvest.config.build_section``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..config import ConfigError, build_sections, replaced_sections
from ..config import param as _field


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole intrinsics of the depth stream; defaults: a RealSense D435 at 848 x 480 (its
    recommended depth mode, ~90 deg horizontal field of view). A D405 is the same model with
    ``baseline_m = 0.018`` (see ``D405``)."""

    width_px: int = _field(848, "image width (px)", 0, 8192)
    height_px: int = _field(480, "image height (px)", 0, 8192)
    fx_px: float = _field(425.0, "focal length along x (px)", 0.0, 1e5)
    fy_px: float = _field(425.0, "focal length along y (px)", 0.0, 1e5)
    cx_px: float = _field(423.5, "principal point x, OpenCV convention: pixel centres at integers (px)",
                          -1e4, 1e4)
    cy_px: float = _field(239.5, "principal point y (px)", -1e4, 1e4)
    near_m: float = _field(0.05, "renderer near clipping plane (m)", 0.0, 10.0)
    far_m: float = _field(2.0, "renderer far clipping plane (m)", 0.0, 100.0)
    min_depth_m: float = _field(0.1, "nearest valid depth; closer pixels read 0 (invalid) (m)", 0.0, 10.0,
                                lo_open=False)
    max_depth_m: float = _field(1.0, "farthest valid depth; farther pixels read 0 (invalid) (m)", 0.0, 100.0)


@dataclass(frozen=True)
class NoiseConfig:
    """Depth noise of an active stereo camera (RealSense D4xx). ``model = "none"`` switches it off.

    Stereo depth error grows with the square of depth: ``sigma_z = z^2 * sigma_d / (f * b)``
    (disparity ``d = f b / z``, so ``dz = z^2 / (f b) dd``), with ``sigma_d`` the sub-pixel disparity
    noise (D4xx: ~0.08 px RMS), ``f`` the focal length in px and ``b`` the stereo baseline.
    """

    model: str = _field("stereo", "noise model", choices=("stereo", "none"))
    baseline_m: float = _field(0.050, "stereo baseline b (D435: 0.050, D405: 0.018) (m)", 0.0, 1.0)
    subpixel_px: float = _field(0.08, "RMS sub-pixel disparity noise sigma_d (px)", 0.0, 10.0, lo_open=False)
    depth_unit_m: float = _field(0.001, "depth quantisation step, the Z16 depth unit; 0: none (m)", 0.0, 0.1,
                                 lo_open=False)
    edge_threshold_m: float = _field(0.008, "depth jump to a neighbour that marks a discontinuity (m)", 0.0, 1.0)
    edge_width_px: int = _field(1, "pixels either side of a discontinuity that may drop out (px)", 0, 20,
                                lo_open=False)
    edge_dropout: float = _field(0.6, "probability that a pixel at a discontinuity reads invalid", 0.0, 1.0,
                                 lo_open=False)
    missing_rate: float = _field(0.01, "probability that any other pixel reads invalid", 0.0, 1.0, lo_open=False)


@dataclass(frozen=True)
class ScanConfig:
    """Camera poses on an arc over the bed (VGN: 6 views at 30 deg from vertical) and how well the
    robot knows them."""

    views: int = _field(6, "number of camera poses N", 0, 100)
    radius_m: float = _field(0.45, "distance from the camera to the bed centre (m)", 0.0, 5.0)
    polar_deg: float = _field(30.0, "angle of the viewing direction from vertical (deg)", 0.0, 80.0,
                              lo_open=False)
    arc_deg: float = _field(360.0, "azimuth span of the arc; 360: evenly round the bed (deg)", 0.0, 360.0,
                            lo_open=False)
    target_height_m: float = _field(0.03, "height above the casing the cameras look at (m)", -1.0, 1.0)
    pose_sigma_m: float = _field(0.001, "per-view camera position error, std per axis (m)", 0.0, 0.1,
                                 lo_open=False)
    pose_sigma_deg: float = _field(0.1, "per-view camera orientation error, std per axis (deg)", 0.0, 10.0,
                                   lo_open=False)
    icp: str = _field("point-to-plane", "ICP refinement of the poses before fusion",
                      choices=("point-to-plane", "point-to-point", "off"))
    icp_voxel_m: float = _field(0.003, "voxel size of the clouds ICP registers (m)", 0.0, 0.05)
    icp_max_distance_m: float = _field(0.008, "largest correspondence distance in ICP (m)", 0.0, 0.1)
    icp_iterations: int = _field(40, "ICP iterations per view and pass", 0, 1000)


@dataclass(frozen=True)
class FusionConfig:
    """TSDF integration (Open3D): VGN's grid and a finer one for the point cloud."""

    vgn_size_m: float = _field(0.30, "edge of VGN's cube (m)", 0.0, 2.0)
    vgn_resolution: int = _field(40, "voxels along each edge of VGN's grid", 0, 512)
    vgn_floor_m: float = _field(0.05, "height of the casing above the cube's bottom (VGN: the table at "
                                      "finger depth) (m)", 0.0, 1.0, lo_open=False)
    vgn_trunc_voxels: float = _field(4.0, "truncation distance of VGN's grid in voxels", 0.0, 100.0)
    voxel_m: float = _field(0.0015, "voxel size of the fine TSDF the point cloud comes from (m)", 0.0, 0.05)
    trunc_voxels: float = _field(4.0, "truncation distance of the fine TSDF in voxels", 0.0, 100.0)
    min_views: int = _field(2, "fine-TSDF voxels seen by fewer views give no points (capped at the "
                                 "number of views)", 0, 1000)


@dataclass(frozen=True)
class EstimateConfig:
    """Mushroom pose estimation on the fused cloud (casing plane, instances, cap fits)."""

    plane_threshold_m: float = _field(0.003, "RANSAC inlier distance to the casing plane (m)", 0.0, 0.1)
    min_height_m: float = _field(0.012, "points lower than this above the casing are dropped (m)", 0.0, 0.2,
                                 lo_open=False)
    grid_m: float = _field(0.001, "cell of the height map that splits instances (m)", 0.0, 0.01)
    peak_radius_m: float = _field(0.012, "two cap tops are at least this far apart (m)", 0.0, 0.1)
    peak_prominence_m: float = _field(0.004, "a cap top rises at least this above the saddle to a "
                                             "higher neighbour (m)", 0.0, 0.1, lo_open=False)
    min_cap_diameter_m: float = _field(0.015, "smaller fitted caps are rejected (m)", 0.0, 0.5, lo_open=False)
    max_cap_diameter_m: float = _field(0.09, "larger fitted caps are rejected (m)", 0.0, 0.5)
    min_points: int = _field(60, "a cap needs at least this many points (a 20 mm cap gives ~150 at 1.5 mm)", 0,
                             10**7, lo_open=False)
    fit_max_points: int = _field(1000, "a cap fit uses a seeded subsample of at most this many points", 20, 10**6)
    min_score: float = _field(0.3, "detections below this confidence are dropped", 0.0, 1.0, lo_open=False)
    fit_loss_m: float = _field(0.001, "scale of the robust (Cauchy) loss in the cap fit (m)", 0.0, 0.1)
    tilt_prior_deg: float = _field(10.0, "std of the weak prior on a cap's tilt in its fit; 0: none (deg)", 0.0,
                                   90.0, lo_open=False)


@dataclass(frozen=True)
class DetectConfig:
    """``mushroom-harvest detect`` on a user's own data: how a cloud is cleaned and the bed found."""

    voxel_m: float = _field(0.0015, "a point cloud is downsampled to one point per voxel of this edge "
                                    "(Open3D voxel_down_sample; the fine TSDF's voxel) (m)", 0.0, 0.05)
    outlier_radius_m: float = _field(0.005, "edge of the cells whose 3 x 3 x 3 block round a point's own is its "
                                            "neighbourhood (at least 2 voxels) (m)", 0.0, 0.1)
    outlier_min_neighbours: int = _field(6, "points with fewer other points in their neighbourhood are "
                                            "outliers; 0: keep all", 0, 1000, lo_open=False)
    casing_cell_m: float = _field(0.015, "cell of the casing height grid heights are measured from (an uneven "
                                        "casing); 0: the RANSAC plane (m)", 0.0, 1.0, lo_open=False)
    casing_band_m: float = _field(0.008, "casing points lie within this of the RANSAC plane (m)", 0.0, 0.1)
    max_height_m: float = _field(0.15, "points farther above the casing are not the bed (m)", 0.0, 2.0)
    margin_m: float = _field(0.01, "fused region of a recording beyond the extent of its casing (m)", 0.0, 1.0,
                             lo_open=False)


_SECTIONS: dict[str, type] = {"camera": CameraConfig, "noise": NoiseConfig, "scan": ScanConfig,
                              "fusion": FusionConfig, "estimate": EstimateConfig, "detect": DetectConfig}


@dataclass(frozen=True)
class PerceptionConfig:
    """All perception parameters; YAML layout ``{camera: {...}, noise: {...}, scan: {...}, ...}``."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    scan: ScanConfig = field(default_factory=ScanConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    estimate: EstimateConfig = field(default_factory=EstimateConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None, where: str = "perception") -> PerceptionConfig:
        """Validated configuration; ConfigError (one line) on the first problem."""
        out = cls(**build_sections(_SECTIONS, data, where))
        out.check(where)
        return out

    def replace(self, **sections: dict[str, Any]) -> PerceptionConfig:
        """A validated copy with some fields changed: ``cfg.replace(scan={"views": 4})``."""
        return PerceptionConfig.from_dict(replaced_sections(self, _SECTIONS, sections, "perception"))

    def check(self, where: str = "perception") -> None:
        """Cross-field rules a single range cannot say."""
        c = self.camera
        if c.far_m <= c.near_m:
            raise ConfigError(f"{where}: camera.far_m = {c.far_m}: must be > near_m = {c.near_m}")
        if c.max_depth_m <= c.min_depth_m:
            raise ConfigError(f"{where}: camera.max_depth_m = {c.max_depth_m}: must be > min_depth_m = "
                              f"{c.min_depth_m}")
        e = self.estimate
        if e.max_cap_diameter_m <= e.min_cap_diameter_m:
            raise ConfigError(f"{where}: estimate.max_cap_diameter_m = {e.max_cap_diameter_m}: must be > "
                              f"min_cap_diameter_m = {e.min_cap_diameter_m}")


#: A RealSense D405 (short range: 18 mm baseline, 0.1 mm depth unit) in the same 848 x 480 mode.
D405 = PerceptionConfig(noise=NoiseConfig(baseline_m=0.018, depth_unit_m=0.0001))
