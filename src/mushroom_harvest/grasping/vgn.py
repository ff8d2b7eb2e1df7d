"""VGN inference: the network on the fused 40^3 TSDF, then VGN's post-processing.

``process`` and ``select`` follow ethz-asl/vgn ``detection.py``:

1. smooth the quality volume with a Gaussian (sigma ``sigma_vox``);
2. keep only voxels in observed free space near a surface: the voxels outside the surface
   (grid value > 0.5) dilated by two voxels without entering the inside (0 < value < 0.5);
3. drop voxels whose predicted width is outside ``[min_width_m, max_width_m]``;
4. threshold the quality at ``threshold``;
5. non-maximum suppression: keep voxels equal to the maximum of their ``nms_size``^3
   neighbourhood;
6. each survivor is a grasp at its voxel's centre with the predicted orientation.

Deviations, each a setting: the opening commanded is the gripper's full opening (the data were
labelled with it, as VGN's were); ``refine_vox`` > 0 moves a grasp to the quality-weighted mean
of the voxel centres within that many voxels (VGN returns the voxel centre: at 7.5 mm voxels
that is up to 6.5 mm off a cap's axis).

VGN sees only its cube (a 30 cm cube centred on the bed). With ``outside = "analytic"`` (the
default) every detection whose grip point lies outside the cube gets the analytic detector's
grasp instead, so beds larger than the cube are still served; ``"skip"`` leaves them out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage

from ..config import Config
from ..perception.estimate import Detection
from ..perception.fusion import Fusion
from .analytic import AnalyticDetector, grip_point
from .grasp import Grasp
from .network import VgnNet, load_checkpoint

SHIPPED_CHECKPOINT = Path(__file__).resolve().parent.parent / "data" / "vgn" / "vgn_mushroom.pt"


@dataclass(frozen=True)
class VgnSettings:
    """VGN's post-processing (defaults: VGN's values)."""

    sigma_vox: float = 1.0
    threshold: float = 0.9
    nms_size: int = 4
    min_width_m: float = 0.01       # VGN: 1.33 voxels of 7.5 mm
    max_width_m: float = 0.07       # VGN: 9.33 voxels
    refine_vox: int = 1
    outside: str = "analytic"       # "analytic" | "skip"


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


def process(grid: np.ndarray, qual: np.ndarray, width_vox: np.ndarray, voxel_m: float,
            s: VgnSettings) -> np.ndarray:
    """VGN's ``process``: smoothed quality, masked to observed free space and width limits."""
    qual = ndimage.gaussian_filter(qual, sigma=s.sigma_vox, mode="nearest")
    qual = np.where(free_space_mask(grid), qual, 0.0)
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
    """VGN on the fused TSDF (``fusion.vgn``)."""

    net: VgnNet
    cfg: Config
    settings: VgnSettings = field(default_factory=VgnSettings)
    device: str = "cpu"
    record: dict = field(default_factory=dict)

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, cfg: Config | None = None,
                        settings: VgnSettings | None = None, device: str = "cpu") -> VgnDetector:
        net, record = load_checkpoint(SHIPPED_CHECKPOINT if path is None else path, device)
        return cls(net, cfg or Config(), settings or VgnSettings(), device, record)

    def volumes(self, fusion: Fusion) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Processed quality, raw quaternions and widths (voxels) for the fused grid."""
        g = fusion.vgn
        qual, rot, width = predict(self.net, g.grid, self.device)
        return process(g.grid, qual, width, g.voxel_m, self.settings), rot, width

    def detect(self, fusion: Fusion, detections: Sequence[Detection]) -> list[Grasp]:
        """Ranked grasps (world frame), best first."""
        g, s = fusion.vgn, self.settings
        qual, rot, _ = self.volumes(fusion)
        res = g.grid.shape[0]
        grasps = []
        for idx in select(qual, s):
            q = rot[:, idx[0], idx[1], idx[2]]
            centre = np.asarray(g.origin) + (idx + 0.5) * g.voxel_m
            if s.refine_vox > 0:
                lo, hi = np.maximum(idx - s.refine_vox, 0), np.minimum(idx + s.refine_vox + 1, res)
                block = qual[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
                ii = np.argwhere(block > 0.0) + lo
                wts = block[block > 0.0]
                centre = np.asarray(g.origin) + ((ii + 0.5) * wts[:, None]).sum(0) / wts.sum() * g.voxel_m
            grasps.append(Grasp(centre, q / np.linalg.norm(q), self.cfg.gripper.max_opening_m,
                                float(qual[tuple(idx)])))
        if s.outside == "analytic":
            lo = np.asarray(g.origin)
            hi = lo + res * g.voxel_m
            out = [d for d in detections if not np.all((grip_point(d) >= lo) & (grip_point(d) < hi))]
            if out:
                grasps += AnalyticDetector(self.cfg).detect(fusion, out)
        return sorted(grasps, key=lambda gr: -gr.quality)
