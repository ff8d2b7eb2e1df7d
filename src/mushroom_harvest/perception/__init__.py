"""Perception, Algorithm 1 lines 2-4: depth images from several poses, ICP + TSDF fusion, and the
pose of every mushroom.

Stages (each a module, joined by small values):

- ``camera``: the ``Camera`` interface and a simulated D435/D405-class depth camera with a stereo
  noise model (``SimulatedDepthCamera``), producing ``DepthFrame`` values;
- ``scan``: camera poses on an arc over the bed, the kinematic pose-error model, ICP refinement;
- ``fusion``: Open3D TSDF integration (a 40^3 grid of a 30 cm cube for VGN, a finer one for the
  point cloud) and point-cloud extraction;
- ``estimate``: casing plane removal, instance separation, per-cap model fit (``Detection``);
- ``ground``: the casing as a local surface where it is not a plane (rough beds); ``colour``: white
  caps on dark casing as a cue, judged against the scan's own casing colours;
- ``perceive``: the stage as a library (``perceive``, ``scan_scene``); ``metrics``: detections against
  ground truth; ``commands``: ``mushroom-harvest scan``;
- ``inputs``, ``bedframe``, ``detect``: ``mushroom-harvest detect`` on a user's own point clouds and
  depth recordings (readers, the casing plane and up direction from the data, the pipeline).

The parameters are ``PerceptionConfig`` (sections camera, noise, scan, fusion, estimate, detect), the
``perception:`` section of the one configuration (``mushroom_harvest.config``), re-exported here.
"""

from __future__ import annotations

from ..config import (
    CameraConfig,
    DetectConfig,
    EstimateConfig,
    FusionConfig,
    NoiseConfig,
    PerceptionConfig,
    ScanConfig,
)

#: A RealSense D405 (short range: 18 mm baseline, 0.1 mm depth unit) in the same 848 x 480 mode.
D405 = PerceptionConfig(noise=NoiseConfig(baseline_m=0.018, depth_unit_m=0.0001))

__all__ = ["D405", "CameraConfig", "DetectConfig", "EstimateConfig", "FusionConfig", "NoiseConfig",
           "PerceptionConfig", "ScanConfig"]
