"""Target selection (Algorithm 1 line 6): the best grasps matched to the nearest estimated
mushroom by Euclidean distance.

Grasps are taken best first; each is matched to the detection whose cap is nearest to its TCP.
The distance is from the TCP to the cap's axis segment (apex down to the cap's underside), so a
grasp anywhere on the cap's rim band is 0 off its own cap whatever its height. The first grasp
that lies within ``max_distance_m`` of its nearest cap (default: that cap's radius, i.e. the TCP
is inside the cap's cylinder) is chosen, together with that mushroom; grasps matching no cap
(on the casing, between caps) are passed over and counted.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..perception.estimate import Detection
from .grasp import Grasp


@dataclass(frozen=True)
class TargetSelection:
    """The chosen mushroom (index into the detections), its grasp (index into the grasps) and why."""

    mushroom_index: int
    grasp_index: int
    grasp: Grasp
    distance_m: float
    scores: dict
    reason: str

    def to_dict(self) -> dict[str, object]:
        return {"mushroom_index": self.mushroom_index, "grasp_index": self.grasp_index,
                "grasp": self.grasp.to_dict(), "distance_m": round(self.distance_m, 6),
                "scores": {k: (round(v, 6) if isinstance(v, float) else v) for k, v in self.scores.items()},
                "reason": self.reason}


def cap_axis_distance(point: np.ndarray, detections: Sequence[Detection]) -> np.ndarray:
    """Distance (m) from ``point`` to each detection's cap axis segment (apex to cap underside)."""
    out = np.empty(len(detections))
    for i, d in enumerate(detections):
        a = np.asarray(d.apex, dtype=float)
        u = np.asarray(d.axis, dtype=float)
        t = float(np.clip((np.asarray(point) - a) @ (-u), 0.0, d.cap_height))
        out[i] = float(np.linalg.norm(np.asarray(point) - (a - t * u)))
    return out


def select_target(grasps: Sequence[Grasp], detections: Sequence[Detection], max_distance_m: float | None = None,
                  mushroom_index: int | None = None) -> TargetSelection | None:
    """The best grasp that matches a detected mushroom, and that mushroom; None when no grasp
    lies within reach of any cap. ``mushroom_index`` restricts the choice to one mushroom."""
    if not grasps or not detections:
        return None
    order = sorted(range(len(grasps)), key=lambda j: -grasps[j].quality)
    passed = 0
    for rank, j in enumerate(order):
        g = grasps[j]
        dist = cap_axis_distance(g.position, detections)
        i = int(np.argmin(dist))
        limit = detections[i].cap_diameter / 2.0 if max_distance_m is None else max_distance_m
        if dist[i] > limit or (mushroom_index is not None and i != mushroom_index):
            passed += 1
            continue
        second = float(np.partition(dist, 1)[1]) if len(dist) > 1 else float("inf")
        scores = {"quality": float(g.quality), "detection_score": float(detections[i].score),
                  "distance_m": float(dist[i]), "limit_m": float(limit), "second_nearest_m": second,
                  "rank": rank, "passed_over": passed, "candidates": len(grasps)}
        reason = (f"grasp {j} (rank {rank + 1} of {len(grasps)}, quality {g.quality:.3f}) is "
                  f"{dist[i] * 1e3:.1f} mm from mushroom {i}'s cap axis (limit {limit * 1e3:.1f} mm; next cap "
                  f"{second * 1e3:.1f} mm)" + (f"; {passed} better grasp(s) matched no cap" if passed else ""))
        return TargetSelection(i, j, g, float(dist[i]), scores, reason)
    return None
