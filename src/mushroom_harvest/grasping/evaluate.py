"""A grasp detector judged on beds: its top grasp on the selected target tried on the true bed.

Each bed goes through the pipeline the harvesting loop runs: the perception scan (``scan_scene``,
the simulated camera), the detector's ranked grasps on its fusion and detections, and target
selection (``select_target``: the best grasp matched to a detected cap). The chosen grasp is
then executed in a fresh simulation of the *true* bed (``trial.GraspTrialSim``: the approach
checked for collisions, close at exactly f_safe, the root released, lift 5 cm, hold 0.2 s). A try
succeeds when the gripper closed, held and lifted the *target* cap (the true mushroom matched to
the selected detection, its apex within ``MATCH_M``) without the measured squeeze exceeding f_safe
(10% solver tolerance).

Reasons (``TryResult.reason``): an outcome of ``trial.OUTCOMES`` (``success``, ``collision``,
``empty``, ``knocked``, ``slipped``, ``over_force``), ``wrong_mushroom`` (held another cap),
``no_grasp`` (no grasp matched a detected cap), ``not_detected`` (the wanted mushroom was not
detected) and ``false_detection`` (the selected detection is no true mushroom).

``grasp_eval`` is ``mushroom-harvest grasp-eval``; ``benchmarks/grasp.py`` uses ``try_target``
for its singles and its cluster targets. ``grasp_eval.json``::

    {"detector": "vgn", "trials": N, "successes": k, "success_rate": k / N,
     "per_bed": [{"scene": "bed.yaml", "target_id": 3, "success": true, "reason": "success"}, ...]}

(``target_id``: the true mushroom's id in the bed file, null when none was chosen.)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import Config
from ..perception.estimate import Detection
from ..scene import Scene
from .grasp import Grasp
from .select import TargetSelection, select_target
from .trial import GraspTrialSim, TrialOutcome

MATCH_M = 0.015   # a detection is a true mushroom when their apexes are this close (m)

REASONS = ("wrong_mushroom", "no_grasp", "not_detected", "false_detection")


def wilson(k: int, n: int, z: float = 1.96) -> list[float]:
    """95% Wilson score interval of a success rate ``k / n``."""
    if n == 0:
        return [0.0, 1.0]
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(float(max(centre - half, 0.0)), 4), round(float(min(centre + half, 1.0)), 4)]


def match(scene: Scene, detections: Sequence[Detection]) -> dict[int, int]:
    """True mushroom id -> index of the detection whose apex is nearest (within ``MATCH_M``)."""
    out = {}
    for m in scene.mushrooms:
        if not detections:
            break
        d = [float(np.linalg.norm(np.asarray(x.apex) - m.apex)) for x in detections]
        if min(d) <= MATCH_M:
            out[m.id] = int(np.argmin(d))
    return out


def true_mushroom(scene: Scene, detection: Detection) -> int | None:
    """The id of the true mushroom nearest to a detection's apex (within ``MATCH_M``), or None."""
    if not scene.mushrooms:
        return None
    d = [float(np.linalg.norm(np.asarray(detection.apex) - m.apex)) for m in scene.mushrooms]
    k = int(np.argmin(d))
    return scene.mushrooms[k].id if d[k] <= MATCH_M else None


@dataclass(frozen=True)
class TryResult:
    """One target tried: the true mushroom it was (None: none chosen), success and why."""

    target_id: int | None
    success: bool
    reason: str
    selection: TargetSelection | None = None
    trial: TrialOutcome | None = None


def try_selection(trials: GraspTrialSim, scene: Scene, detections: Sequence[Detection],
                  selection: TargetSelection | None, target_id: int | None = None) -> TryResult:
    """Execute a selection's grasp on the true bed and judge it. ``target_id``: the true mushroom
    wanted (None: the one matched to the selected detection)."""
    if selection is None:
        return TryResult(target_id, False, "no_grasp")
    chosen = true_mushroom(scene, detections[selection.mushroom_index])
    wanted = chosen if target_id is None else target_id
    out = trials.run(selection.grasp)
    if wanted is None:
        return TryResult(None, False, "false_detection", selection, out)
    on_target = out.mushroom_id == wanted and chosen == wanted
    reason = out.outcome if (on_target or not out.success) else "wrong_mushroom"
    return TryResult(wanted, bool(out.success and on_target), reason, selection, out)


def try_target(trials: GraspTrialSim, scene: Scene, detections: Sequence[Detection], grasps: Sequence[Grasp],
               target_id: int | None = None, matched: dict[int, int] | None = None) -> TryResult:
    """Select the target as the harvesting loop does and try its top grasp. ``target_id`` None:
    whatever ``select_target`` chooses; else the selection restricted to the detection matched to
    that true mushroom (``not_detected`` when there is none)."""
    if target_id is None:
        return try_selection(trials, scene, detections, select_target(grasps, detections))
    matched = match(scene, detections) if matched is None else matched
    if target_id not in matched:
        return TryResult(target_id, False, "not_detected")
    sel = select_target(grasps, detections, mushroom_index=matched[target_id])
    return try_selection(trials, scene, detections, sel, target_id)


def grasp_eval(scenes: Sequence[tuple[str, Scene]], detector: Any, detector_name: str, cfg: Config | None = None,
               seed: int = 0, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Scan each bed, select its target, try the top grasp: the ``grasp_eval.json`` document."""
    from ..perception.perceive import scan_scene

    cfg = cfg or Config()
    note = progress or (lambda _msg: None)
    per_bed: list[dict[str, Any]] = []
    for k, (name, scene) in enumerate(scenes):
        res = scan_scene(scene, cfg.perception, seed=seed)
        grasps = detector.detect(res.fusion, res.detections)
        with GraspTrialSim(scene, cfg, local=False) as trials:   # the judge simulates the whole bed
            r = try_target(trials, scene, res.detections, grasps)
        per_bed.append({"scene": name, "target_id": r.target_id, "success": r.success, "reason": r.reason})
        note(f"[{k + 1}/{len(scenes)}] {name}: {len(res.detections)} detected, {len(grasps)} grasps, "
             f"target {r.target_id}: {r.reason}")
    n, ok = len(per_bed), sum(b["success"] for b in per_bed)
    return {"detector": detector_name, "trials": n, "successes": ok,
            "success_rate": round(ok / n, 4) if n else None, "per_bed": per_bed}
