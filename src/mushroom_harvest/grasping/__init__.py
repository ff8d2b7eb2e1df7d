"""Grasping, Algorithm 1 lines 5-6: grasp candidates on the fused bed and the target.

- ``grasp``: the ``Grasp`` value (world frame; the hand's +z is the approach, fingers close
  along y, position the TCP);
- ``network``: VGN's 3D CNN (Breyer et al. 2020) and its checkpoint file;
- ``vgn``: VGN inference and post-processing (``VgnDetector``);
- ``analytic``: top-down antipodal grasps on the detected caps (``AnalyticDetector``);
- ``trial``: a simulated close-and-lift grasp trial at f_safe (``GraspTrialSim``);
- ``data``: self-supervised grasp data on generated beds (VGN's recipe), its on-disk format;
- ``train``: training VGN on that data on a CPU (or ``--device cuda``);
- ``select``: target selection, the best grasps matched to the nearest mushroom;
- ``commands``: ``mushroom-harvest grasp``, ``grasp-data``, ``train-vgn``.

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
                  cfg: Config | None = None) -> GraspDetector:
    """``"analytic"`` or ``"vgn"`` (``checkpoint`` None: the shipped one)."""
    cfg = cfg or Config()
    if name == "analytic":
        from .analytic import AnalyticDetector
        return AnalyticDetector(cfg)
    if name == "vgn":
        from .vgn import VgnDetector
        return VgnDetector.from_checkpoint(checkpoint, cfg)
    raise ConfigError(f"--detector = {name!r}: must be one of {', '.join(DETECTORS)}")


__all__ = ["DETECTORS", "Grasp", "GraspDetector", "TargetSelection", "make_detector", "select_target"]
