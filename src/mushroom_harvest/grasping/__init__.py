"""Grasping, Algorithm 1 lines 5-6: grasp candidates on the fused bed and the target.

- ``grasp``: the ``Grasp`` value (world frame; the hand's +z is the approach, fingers close
  along y, position the TCP);
- ``network``: VGN's 3D CNN (Breyer et al. 2020), its checkpoint file and VGN's own weights
  (``load_weights``: this project's layout or ethz-asl/vgn's, by a key map);
- ``vgn``: VGN inference and post-processing (``VgnDetector``), the grasp conventions of this
  project's network and of VGN's published one (``GraspConvention``);
- ``analytic``: top-down antipodal grasps on the detected caps (``AnalyticDetector``);
- ``trial``: a simulated close-and-lift grasp trial at f_safe (``GraspTrialSim``);
- ``data``: self-supervised grasp data on generated beds (VGN's recipe), its on-disk format;
- ``train``: training VGN on that data on a CPU (or ``--device cuda``);
- ``select``: target selection, the best grasps matched to the nearest mushroom;
- ``evaluate``: a detector's top grasp on the selected target tried on the true bed (``grasp-eval``
  and ``benchmarks/grasp.py``);
- ``commands``: ``mushroom-harvest grasp``, ``grasp-eval``, ``grasp-data``, ``train-vgn``.

See ``docs/grasping.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

from ..config import Config, ConfigError
from ..perception.estimate import Detection
from ..perception.fusion import Fusion
from .grasp import Grasp
from .select import TargetSelection, select_target

DETECTORS = ("analytic", "vgn")


class GraspDetector(Protocol):
    """Anything that turns the fused bed and its detections into ranked grasps."""

    def detect(self, fusion: Fusion, detections: Sequence[Detection]) -> list[Grasp]:
        """Grasps in the world frame, best first."""
        ...


def make_detector(name: str = "analytic", checkpoint: str | Path | None = None,
                  cfg: Config | None = None, weights: str | Path | None = None) -> GraspDetector:
    """``"analytic"`` or ``"vgn"``.

    VGN's network comes from ``weights`` (a file in this project's checkpoint format or VGN's
    own state-dict layout, e.g. ethz-asl/vgn's ``vgn_conv.pth``; ``network.load_weights``), else
    ``checkpoint`` (the same, the older name), else ``harvest.vgn_weights`` of ``cfg`` where the
    configuration has it and it is set, else the shipped checkpoint. ``weights`` or
    ``checkpoint`` with the analytic detector is an error: it has no network."""
    cfg = cfg or Config()
    if name not in DETECTORS:
        raise ConfigError(f"--detector = {name!r}: must be one of {', '.join(DETECTORS)}")
    if weights is not None and checkpoint is not None:
        raise ConfigError("--weights and --checkpoint both given: give one (either reads both layouts)")
    path = weights if weights is not None else checkpoint
    if name == "analytic":
        if path is not None:
            flag = "--weights" if weights is not None else "--checkpoint"
            raise ConfigError(f"{flag} = {path}: only the vgn detector has a network (--detector vgn)")
        from .analytic import AnalyticDetector
        return AnalyticDetector(cfg)
    from .vgn import VgnDetector
    if path is None:
        path = getattr(cfg.harvest, "vgn_weights", None) or None
    return VgnDetector.from_checkpoint(path, cfg)


__all__ = ["DETECTORS", "Grasp", "GraspDetector", "TargetSelection", "make_detector", "select_target"]
