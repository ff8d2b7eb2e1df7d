"""Detections against ground truth: matching by nearest apex and the issue's error measures.

A detection matches a mushroom when their apexes are within ``MATCH_RADIUS_M`` (15 mm); the
matching is one-to-one and minimises the total apex distance (Hungarian, scipy). Recall is matched
mushrooms over mushrooms, precision matched detections over detections. Per match: apex error
(mm), axis error (deg, angle between the unit axes), cap diameter error (mm, absolute).
A mushroom is in a *cluster* when its cap comes within ``CLUSTER_GAP_M`` of another's (in plan).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..scene import MushroomSpec, Scene
from .estimate import Detection

MATCH_RADIUS_M = 0.015
CLUSTER_GAP_M = 0.002


@dataclass(frozen=True)
class Match:
    mushroom_id: int
    in_cluster: bool
    apex_error_mm: float
    axis_error_deg: float
    cap_diameter_error_mm: float
    tilt_deg: float


@dataclass(frozen=True)
class Evaluation:
    n_mushrooms: int
    n_detections: int
    matches: list[Match] = field(default_factory=list)

    @property
    def recall(self) -> float:
        return len(self.matches) / self.n_mushrooms if self.n_mushrooms else 1.0

    @property
    def precision(self) -> float:
        return len(self.matches) / self.n_detections if self.n_detections else 1.0

    def to_dict(self) -> dict[str, object]:
        def stats(values: Sequence[float]) -> dict[str, float | None]:
            if not values:
                return {"median": None, "p95": None, "max": None}
            v = np.asarray(values)
            return {"median": round(float(np.median(v)), 4), "p95": round(float(np.percentile(v, 95)), 4),
                    "max": round(float(v.max()), 4)}

        return {
            "n_mushrooms": self.n_mushrooms, "n_detections": self.n_detections, "n_matched": len(self.matches),
            "recall": round(self.recall, 4), "precision": round(self.precision, 4),
            "apex_error_mm": stats([m.apex_error_mm for m in self.matches]),
            "axis_error_deg": stats([m.axis_error_deg for m in self.matches]),
            "cap_diameter_error_mm": stats([m.cap_diameter_error_mm for m in self.matches]),
            "matches": [m.__dict__ for m in self.matches],
        }


def in_clusters(mushrooms: Sequence[MushroomSpec], gap_m: float = CLUSTER_GAP_M) -> list[bool]:
    """Whether each mushroom's cap touches (comes within ``gap_m`` of) another's, in plan."""
    out = []
    for m in mushrooms:
        c = m.cap_base_centre[:2]
        out.append(any(o is not m and np.linalg.norm(o.cap_base_centre[:2] - c) <
                       (o.cap_diameter + m.cap_diameter) / 2.0 + gap_m for o in mushrooms))
    return out


def axis_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def evaluate(detections: Sequence[Detection], scene: Scene, radius_m: float = MATCH_RADIUS_M) -> Evaluation:
    """Match detections to the scene's mushrooms and measure the errors."""
    truth = list(scene.mushrooms)
    if not truth or not detections:
        return Evaluation(len(truth), len(detections))
    gt = np.array([m.apex for m in truth])
    est = np.array([d.apex for d in detections])
    dist = np.linalg.norm(gt[:, None, :] - est[None, :, :], axis=2)
    cost = np.where(dist <= radius_m, dist, 1e3)
    rows, cols = linear_sum_assignment(cost)
    cluster = in_clusters(truth)
    matches = []
    for i, j in zip(rows, cols, strict=True):
        if dist[i, j] > radius_m:
            continue
        m, d = truth[i], detections[j]
        matches.append(Match(m.id, cluster[i], 1e3 * float(dist[i, j]), axis_angle_deg(d.axis, m.axis),
                             1e3 * abs(d.cap_diameter - m.cap_diameter), m.tilt_deg))
    return Evaluation(len(truth), len(detections), matches)
