"""VGN inference: the network on the fused 40^3 TSDF, then VGN's post-processing.

``process`` and ``select`` follow ethz-asl/vgn ``detection.py``:

1. smooth the quality volume with a Gaussian (sigma ``sigma_vox``);
2. keep only voxels in observed free space near a surface: the voxels outside the surface
   (grid value > 0.5) dilated by two voxels without entering the inside (0 < value < 0.5);
3. drop voxels whose predicted width is outside ``[min_width_m, max_width_m]``;
4. threshold the quality at ``threshold``;
5. non-maximum suppression: keep voxels equal to the maximum of their ``nms_size``^3
   neighbourhood;
6. each survivor is a grasp at its voxel with the predicted orientation.

Deviations, each a setting: the opening commanded is the gripper's full opening (VGN's too: its
simulated and real hands open fully before every grasp; the predicted width only filters, step
3); ``refine_vox`` > 0 moves a grasp to the quality-weighted mean of the voxels within that many
voxels (VGN returns the voxel itself: at 7.5 mm voxels that is up to 6.5 mm off a cap's axis);
grasps are ranked by quality (VGN's simulated experiments execute a random one of the survivors,
its real robot the highest), because target selection takes the best first.

The grasp conventions a network was trained with (``GraspConvention``), read from VGN's code
(``perception.py``, ``detection.py``, ``grasp.py``, ``simulation.py``, ``scripts/
generate_data.py``, ``scripts/construct_dataset.py``, ``dataset.py``, ``config/panda_grasp.yaml``)
and where this project differs:

- *Input*: Open3D's ``UniformTSDFVolume`` over a 30 cm cube at 40^3 (7.5 mm voxels), truncation
  4 voxels, read through ``extract_voxel_grid``: ``(tsdf + 1) / 2`` where a voxel was observed and
  |tsdf| < 0.98, else 0; positive tsdf in front of a surface (free space), index order (x, y, z),
  the cube's axes the world's with z up and the table 5 cm (VGN's finger depth) above its floor.
  ``perception.fusion`` builds exactly that grid (same library and rule): no difference.
- *Position*: VGN labels a grasp at position ``p`` (cube frame) in voxel ``round(p / voxel)`` and
  returns voxel ``i`` as the grasp at ``i * voxel``: the voxel's *corner* in Open3D's frame, whose
  TSDF sample sits at ``(i + 0.5) * voxel`` (its README says "the center of the voxel"; the code
  is what the network learned). This project's data assign ``floor(p / voxel)``, so its grasps sit
  at ``(i + 0.5) * voxel``: ``voxel_anchor`` 0.0 against 0.5, 3.75 mm along each axis.
- *Grasp frame*: both put +z along the approach, the fingers closing along y, the quaternion
  ``[x, y, z, w]`` (scipy's order), the twin rotated by pi about z equivalent: no difference.
  The *origin* differs: VGN's TCP lies ``finger_depth`` = 5 cm behind the finger tips (its data
  place the tips ``depth`` past a surface point with the TCP ``finger_depth - depth`` in front of
  it; on its Panda the TCP is 0.065 m from the flange), this project's TCP is the middle of the
  pads, 0.1034 m from the flange and ``FINGER_JOINT_Z_M + finger_length_m - TCP_OFFSET_M`` (9 mm)
  behind the tips. A VGN grasp moves ``finger_depth_m - 9 mm`` (41 mm) along its approach so the
  finger tips land where VGN put them (VGN's flange-based offset, 0.1034 - 0.065 = 38.4 mm, agrees
  within 2.6 mm). Unshifted, the TCPs float 2-3 cm above the caps, as the first look found.
- *Width*: predicted in voxels, metres = voxels x voxel edge; VGN keeps 1.33-9.33 voxels
  (1-7 cm): the same limits here (``min_width_m``, ``max_width_m``).
- *Voxel size*: VGN's network learned 7.5 mm voxels (``6 x finger_depth / 40``); its widths and
  geometry are in voxels, so a grid of another voxel size is refused for VGN's weights.
- *Post-processing*: VGN's, above; for VGN's weights ``VgnSettings.vgn()`` (no refinement).

VGN sees only its cube (a 30 cm cube centred on the bed). With ``outside = "analytic"`` (the
default) every detection whose grip point lies outside the cube gets the analytic detector's
grasp instead, so beds larger than the cube are still served; ``"skip"`` leaves them out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial.transform import Rotation

from ..config import Config, ConfigError
from ..hand import FINGER_JOINT_Z_M, TCP_OFFSET_M
from ..perception.estimate import Detection
from ..perception.fusion import Fusion
from .analytic import AnalyticDetector, grip_point
from .grasp import Grasp
from .network import LAYOUT_VGN, VgnNet, load_weights

SHIPPED_CHECKPOINT = Path(__file__).resolve().parent.parent / "data" / "vgn" / "vgn_mushroom.pt"

VGN_FINGER_DEPTH_M = 0.05    # ethz-asl/vgn Gripper.finger_depth: its TCP to the finger tips
VGN_VOXEL_M = 0.0075         # ethz-asl/vgn: a 6 x finger_depth = 30 cm cube at 40 voxels


@dataclass(frozen=True)
class GraspConvention:
    """Where a network's grasp for voxel ``i`` is: ``origin + (i + voxel_anchor) * voxel``, and
    what that point is on the hand: this project's TCP (``finger_depth_m`` None) or a TCP that
    lies ``finger_depth_m`` behind the finger tips (VGN's). ``voxel_m`` None: any voxel size."""

    name: str
    voxel_anchor: float
    finger_depth_m: float | None = None
    voxel_m: float | None = None

    def tcp_shift_m(self, cfg: Config) -> float:
        """How far along the approach this project's TCP lies from the network's grasp point: the
        finger tips are ``finger_depth_m`` past the network's point and 9 mm past this TCP."""
        if self.finger_depth_m is None:
            return 0.0
        tips_past_tcp = FINGER_JOINT_Z_M + cfg.gripper.finger_length_m - TCP_OFFSET_M
        return self.finger_depth_m - tips_past_tcp


#: This project's data and checkpoints: the voxel's centre is the TCP.
PROJECT_CONVENTION = GraspConvention("mushroom-harvest", 0.5)
#: ethz-asl/vgn's: voxel i is the grasp at i x voxel, its TCP 5 cm behind the finger tips.
VGN_CONVENTION = GraspConvention("ethz-asl/vgn", 0.0, VGN_FINGER_DEPTH_M, VGN_VOXEL_M)


@dataclass(frozen=True)
class VgnSettings:
    """VGN's post-processing for this project's network (``vgn()``: VGN's own, for its weights).

    Where they differ from VGN's and why: ``threshold`` 0.5, not 0.9 (this network is trained
    with each class weighted to half the loss, so 0.5 is where it rates success and failure
    alike; its peaks on caps lie at 0.7-0.8, and VGN's 0.9 leaves no grasp on most beds);
    ``refine_vox`` 1 (below); ``inside_vox`` 4 (``grasp_mask``: the TCP lies inside the cap).
    ``opening``: a network trained on data whose trials opened the hand as the harvest does
    (``grasp-data --opening cap``) gets ``width``: each grasp opens to its predicted width plus the
    harvest's 1 cm (``task.GRASP_CLEARANCE_M``), as its trials did."""

    sigma_vox: float = 1.0
    threshold: float = 0.5
    nms_size: int = 4
    min_width_m: float = 0.01       # VGN: 1.33 voxels of 7.5 mm
    max_width_m: float = 0.07       # VGN: 9.33 voxels
    refine_vox: int = 1
    outside: str = "analytic"       # "analytic" | "skip"
    inside_vox: int = 4             # the mask reaches this far into surfaces (0: VGN's free space only)
    opening: str = "full"           # "full": the hand opens fully (VGN); "width": predicted width + 1 cm

    @staticmethod
    def vgn(**changes: object) -> VgnSettings:
        """VGN's own post-processing: threshold 0.9, the grasp at its voxel (no refinement), VGN's
        free-space mask."""
        return replace(VgnSettings(threshold=0.9, refine_vox=0, inside_vox=0), **changes)  # type: ignore[arg-type]


def predict(net: VgnNet, grid: np.ndarray, device: str = "cpu") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The network's quality, quaternion (4, R, R, R) and width (voxels) volumes for one grid."""
    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(grid, dtype=np.float32))[None, None].to(device)
        q, r, w = net(x)
    return q[0].cpu().numpy(), r[0].cpu().numpy(), w[0].cpu().numpy()


def free_space_mask(grid: np.ndarray) -> np.ndarray:
    """VGN's mask of observed free space near surfaces: the voxels outside a surface (grid value
    > 0.5) dilated by two voxels without entering the inside (0 < value < 0.5)."""
    outside = grid > 0.5
    inside = (grid > 1e-3) & (grid < 0.5)
    return ndimage.binary_dilation(outside, iterations=2, mask=~inside)


def grasp_mask(grid: np.ndarray, inside_vox: int) -> np.ndarray:
    """Where a grasp may be: VGN's free space near surfaces, and (``inside_vox`` > 0) the observed
    voxels up to ``inside_vox`` steps into a surface from free space.

    VGN's grasp point lies 5 cm behind the finger tips, outside the object, so VGN keeps free
    space only. This project's grasp point is the TCP between the finger pads: inside the cap
    (on its axis 15-18 mm below the apex), where the TSDF is "inside" (0 < value < 0.5). Of the
    successes in the grasp data, VGN's mask keeps 6%; reaching 4 voxels (3 cm, the TSDF's
    truncation) into surfaces keeps 95% (the rest lie in unobserved voxels)."""
    mask = free_space_mask(grid)
    if inside_vox > 0:
        mask |= ndimage.binary_dilation(grid > 0.5, iterations=inside_vox, mask=grid > 1e-3)
    return mask


def process(grid: np.ndarray, qual: np.ndarray, width_vox: np.ndarray, voxel_m: float,
            s: VgnSettings) -> np.ndarray:
    """VGN's ``process``: smoothed quality, masked to where a grasp may be (``grasp_mask``) and
    to the width limits."""
    qual = ndimage.gaussian_filter(qual, sigma=s.sigma_vox, mode="nearest")
    qual = np.where(grasp_mask(grid, s.inside_vox), qual, 0.0)
    width_m = width_vox * voxel_m
    return np.where((width_m < s.min_width_m) | (width_m > s.max_width_m), 0.0, qual)


def select(qual: np.ndarray, s: VgnSettings) -> np.ndarray:
    """VGN's ``select``: threshold and non-maximum suppression; the surviving voxel indices
    (K, 3), best first."""
    qual = np.where(qual < s.threshold, 0.0, qual)
    peak = ndimage.maximum_filter(qual, size=s.nms_size)
    keep = np.argwhere((qual == peak) & (qual > 0.0))
    return keep[np.argsort(-qual[tuple(keep.T)], kind="stable")]


@dataclass
class VgnDetector:
    """VGN on the fused TSDF (``fusion.vgn``), its grasps in this project's TCP convention."""

    net: VgnNet
    cfg: Config
    settings: VgnSettings = field(default_factory=VgnSettings)
    device: str = "cpu"
    record: dict = field(default_factory=dict)
    convention: GraspConvention = PROJECT_CONVENTION

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, cfg: Config | None = None,
                        settings: VgnSettings | None = None, device: str = "cpu") -> VgnDetector:
        """A checkpoint of this project or weights in VGN's layout (``network.load_weights``);
        VGN's weights get VGN's conventions and, unless ``settings`` says otherwise, VGN's own
        post-processing."""
        net, record, layout = load_weights(SHIPPED_CHECKPOINT if path is None else path, device)
        if layout == LAYOUT_VGN:
            return cls(net, cfg or Config(), settings or VgnSettings.vgn(), device, record, VGN_CONVENTION)
        opening = "width" if record.get("opening") == "cap" else "full"
        return cls(net, cfg or Config(), settings or VgnSettings(opening=opening), device, record, PROJECT_CONVENTION)

    def volumes(self, fusion: Fusion) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Processed quality, raw quaternions and widths (voxels) for the fused grid."""
        g = fusion.vgn
        c = self.convention
        if c.voxel_m is not None and abs(g.voxel_m - c.voxel_m) > 1e-6:
            raise ConfigError(f"perception.fusion vgn_size_m / vgn_resolution = {g.voxel_m * 1e3:.2f} mm voxels: "
                              f"{c.name}'s network was trained on {c.voxel_m * 1e3:.2f} mm voxels "
                              f"(a 30 cm cube at 40^3)")
        qual, rot, width = predict(self.net, g.grid, self.device)
        return process(g.grid, qual, width, g.voxel_m, self.settings), rot, width

    def grasp_at(self, fusion: Fusion, qual: np.ndarray, rot: np.ndarray, idx: np.ndarray,
                 width_vox: np.ndarray | None = None) -> Grasp:
        """The grasp of voxel ``idx`` in the world frame and this project's TCP convention; its
        opening the hand's full one, or (``settings.opening`` width) the predicted width there plus 1 cm."""
        g, s, c = fusion.vgn, self.settings, self.convention
        res = g.grid.shape[0]
        q = rot[:, idx[0], idx[1], idx[2]]
        q = q / np.linalg.norm(q)
        point = np.asarray(g.origin) + (idx + c.voxel_anchor) * g.voxel_m
        if s.refine_vox > 0:
            lo, hi = np.maximum(idx - s.refine_vox, 0), np.minimum(idx + s.refine_vox + 1, res)
            block = qual[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
            ii = np.argwhere(block > 0.0) + lo
            wts = block[block > 0.0]
            point = np.asarray(g.origin) + ((ii + c.voxel_anchor) * wts[:, None]).sum(0) / wts.sum() * g.voxel_m
        tcp = point + c.tcp_shift_m(self.cfg) * Rotation.from_quat(q).apply([0.0, 0.0, 1.0])
        opening = self.cfg.gripper.max_opening_m
        if s.opening == "width" and width_vox is not None:
            from ..task import GRASP_CLEARANCE_M

            opening = float(min(width_vox[tuple(idx)] * g.voxel_m + GRASP_CLEARANCE_M, opening))
        return Grasp(tcp, q, opening, float(qual[tuple(idx)]))

    def detect(self, fusion: Fusion, detections: Sequence[Detection]) -> list[Grasp]:
        """Ranked grasps (world frame), best first."""
        g, s = fusion.vgn, self.settings
        qual, rot, width = self.volumes(fusion)
        res = g.grid.shape[0]
        grasps = [self.grasp_at(fusion, qual, rot, idx, width) for idx in select(qual, s)]
        if s.outside == "analytic":
            lo = np.asarray(g.origin)
            hi = lo + res * g.voxel_m
            out = [d for d in detections if not np.all((grip_point(d) >= lo) & (grip_point(d) < hi))]
            if out:
                grasps += AnalyticDetector(self.cfg).detect(fusion, out)
        return sorted(grasps, key=lambda gr: -gr.quality)
