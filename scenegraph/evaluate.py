"""Metrics of the paper's Tables III/IV: static objects and intersections against ground truth.

Static objects: a prediction matches a ground-truth object of the same canonical class whose
ground-plane centre distance is below ``object_match_m`` (2 m); one to one, by minimum total distance
(optimal assignment, per class). precision = matches / predictions, recall = matches / ground truth,
mIoU = mean 3-D IoU (exact, yaw-rotated boxes) over the matched pairs (0 when nothing matches).

Intersections (paper protocol): a prediction is correct when its nearest reference is closer than
``intersection_match_m`` (50 m), and a reference is found when its nearest prediction is; precision and
recall are those fractions, F1 their harmonic mean. Not one to one by default (two predictions next to
one reference both count); ``intersections_one_to_one`` uses an optimal one-to-one assignment instead.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from scenegraph.boxes import GroundBox, iou
from scenegraph.config import EvalParams


@dataclass(frozen=True)
class LabelledBox:
    label: str  # canonical class
    box: GroundBox  # world frame


@dataclass(frozen=True)
class DetectionScores:
    precision: float
    recall: float
    f1: float
    n_predicted: int
    n_reference: int
    n_matched: int
    diagnostics: dict = field(default_factory=dict)


def f1_score(precision: float, recall: float) -> float:
    return 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0


def _ratio(num: int, den: int) -> float:
    return num / den if den else 0.0


def static_object_scores(predicted: list[LabelledBox], reference: list[LabelledBox],
                         params: EvalParams = EvalParams()) -> DetectionScores:
    matched_ious: list[float] = []
    per_class = {}
    for label in sorted({b.label for b in predicted} | {b.label for b in reference}):
        pred = [b.box for b in predicted if b.label == label]
        ref = [b.box for b in reference if b.label == label]
        pairs = _assign([p.center[:2] for p in pred], [r.center[:2] for r in ref], params.object_match_m)
        ious = [iou(pred[i], ref[j]) for i, j in pairs]
        matched_ious += ious
        per_class[label] = {"predicted": len(pred), "reference": len(ref), "matched": len(pairs),
                            "mIoU": float(np.mean(ious)) if ious else 0.0}
    n = len(matched_ious)
    p, r = _ratio(n, len(predicted)), _ratio(n, len(reference))
    return DetectionScores(p, r, f1_score(p, r), len(predicted), len(reference), n,
                           {"mIoU": float(np.mean(matched_ious)) if n else 0.0, "per_class": per_class})


def _assign(a: list, b: list, max_distance: float) -> list[tuple[int, int]]:
    """Optimal one-to-one pairs closer than ``max_distance``."""
    if not a or not b:
        return []
    cost = cdist(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    gated = np.where(cost < max_distance, cost, 1e9)
    rows, cols = linear_sum_assignment(gated)
    return [(int(i), int(j)) for i, j in zip(rows, cols) if cost[i, j] < max_distance]


def _xy(points) -> np.ndarray:
    a = np.asarray(points, dtype=float)
    return a.reshape(-1, a.shape[-1])[:, :2] if a.size else np.zeros((0, 2))


def intersection_scores(predicted: np.ndarray, reference: np.ndarray,
                        params: EvalParams = EvalParams()) -> DetectionScores:
    """``predicted`` (P, 2 or 3) and ``reference`` (R, 2 or 3) positions; the ground plane is x-y."""
    pred, ref = _xy(predicted), _xy(reference)
    radius = params.intersection_match_m
    if params.intersections_one_to_one:
        n = len(_assign(list(pred), list(ref), radius))
        p, r = _ratio(n, len(pred)), _ratio(n, len(ref))
        return DetectionScores(p, r, f1_score(p, r), len(pred), len(ref), n, {"protocol": "one-to-one"})
    if len(pred) == 0 or len(ref) == 0:
        return DetectionScores(0.0, 0.0, 0.0, len(pred), len(ref), 0, {"protocol": "nearest"})
    d = cdist(pred, ref)
    correct = d.min(axis=1) < radius
    found = d.min(axis=0) < radius
    p, r = float(correct.mean()), float(found.mean())
    return DetectionScores(p, r, f1_score(p, r), len(pred), len(ref), int(correct.sum()),
                           {"protocol": "nearest", "references_found": int(found.sum()),
                            "nearest_reference_m": d.min(axis=1).round(3).tolist()})
