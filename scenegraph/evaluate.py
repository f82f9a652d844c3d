"""Metrics of the paper's Tables III/IV: static objects and intersections against ground truth.

Static objects: a prediction matches a ground-truth object of the same canonical class whose
ground-plane centre distance is below ``object_match_m`` (2 m); one to one, by minimum total distance
(optimal assignment, per class). precision = matches / predictions, recall = matches / ground truth,
mIoU = mean 3-D IoU (exact, yaw-rotated boxes) over the matched pairs (0 when nothing matches).

Intersections (paper protocol): a prediction is correct when its nearest reference is closer than
``intersection_match_m`` (50 m), and a reference is found when its nearest prediction is; precision and
recall are those fractions, F1 their harmonic mean. Not one to one by default (two predictions next to
one reference both count); ``intersections_one_to_one`` uses an optimal one-to-one assignment instead.

Dynamic tracks (``dynamic_track_scores``), in the ground-truth frame and simulator time: a track follows the actor
(moving actor or parked car) with the smallest median ground-plane distance between the track's observations and the
actor's position at the observation times, when that median is below ``TRACK_FOLLOW_M`` (3 m); otherwise it is a
false track. Fragmentation: following tracks per actor followed, and the actors followed by more than one track (also
per (actor, agent): one agent's tracker fragmenting an actor, not several agents each seeing it). State: the track's
parked/moving against the actor's ground-truth motion extent (``scenegraph.tracks.motion_extent``, sampled at 10 Hz)
over the track's span (first to last observation), parked below ``TrackParams.parked_motion_m`` (8 m).
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from scenegraph.boxes import GroundBox, iou
from urbansg.core.scenegraph_config import EvalParams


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


# -- dynamic tracks ------------------------------------------------------------------------------
TRACK_FOLLOW_M = 3.0  # a track follows the actor whose median ground-plane distance over its observations is below this


@dataclass(frozen=True)
class TrackToScore:
    parked: bool  # the track's state (scenegraph.tracks: motion extent < parked_motion_m)
    agent: str
    stamps: np.ndarray  # (N,) simulator time of each observation
    xy: np.ndarray  # (N, 2) ground-truth frame


@dataclass(frozen=True)
class TrackScores:
    count: int  # tracks scored
    following: int  # tracks that follow a real actor
    actors_followed: int  # real actors followed by at least one track
    fragmented_actors: int  # actors followed by more than one track
    actor_agent_pairs: int  # (actor, agent) pairs with at least one track of that agent following that actor
    fragmented_pairs: int  # of those, pairs with more than one track (one agent's tracker fragmented the actor)
    state_confusion: dict  # ground-truth state -> track state -> count, over the following tracks
    median_distance_m: float  # median over the following tracks of their median distance to their actor (nan: none)
    followed: tuple  # per track: the actor id it follows, or None (a false track)
    actors_followed_by_kind: dict = field(default_factory=dict)

    @property
    def following_fraction(self) -> float:
        return self.following / self.count if self.count else float("nan")

    @property
    def tracks_per_actor(self) -> float:
        return self.following / self.actors_followed if self.actors_followed else float("nan")

    @property
    def tracks_per_actor_agent(self) -> float:
        return self.following / self.actor_agent_pairs if self.actor_agent_pairs else float("nan")

    @property
    def state_right(self) -> int:
        return sum(self.state_confusion.get(s, {}).get(s, 0) for s in ("parked", "moving"))

    @property
    def state_accuracy(self) -> float:
        return self.state_right / self.following if self.following else float("nan")


def actor_motion_m(actor, t0: float, t1: float, rate_hz: float = 10.0, max_samples: int = 5000) -> float:
    """Ground-truth motion extent (scenegraph.tracks.motion_extent: diameter in the ground plane) of an actor
    over [t0, t1], sampled at ``rate_hz`` (0 for a parked one)."""
    from scenegraph.tracks import motion_extent

    if actor.parked or t1 <= t0:
        return 0.0
    n = int(min(max_samples, max(2, np.ceil((t1 - t0) * rate_hz) + 1)))
    return motion_extent(np.asarray(actor.xy(np.linspace(t0, t1, n)), float))


def _chunks(sizes: list[int], budget: int) -> list[tuple[int, int]]:
    """Consecutive index ranges whose sizes add up to about ``budget`` (at least one item each)."""
    out, lo, n = [], 0, 0
    for i, k in enumerate(sizes):
        if i > lo and n + k > budget:
            out.append((lo, i))
            lo, n = i, 0
        n += k
    if lo < len(sizes):
        out.append((lo, len(sizes)))
    return out


def _nearest(xy: np.ndarray, moving_xy: np.ndarray, standing_xy: np.ndarray, standing, going) -> tuple:
    """(actor, median distance) of the actor nearest to a track's observations ``xy`` (N, 2); ``moving_xy``:
    (A, N, 2) the moving actors at the observation times. (None, inf) without observations or actors."""
    if len(xy) == 0:
        return None, float("inf")
    options = []
    if len(standing):
        options += zip(np.median(np.linalg.norm(standing_xy[:, None, :] - xy[None], axis=2), axis=1), standing)
    if len(going):
        options += zip(np.median(np.linalg.norm(moving_xy - xy[None], axis=2), axis=1), going)
    if not options:
        return None, float("inf")
    d, actor = min(options, key=lambda o: (float(o[0]), o[1].id))
    return actor, float(d)


def dynamic_track_scores(tracks: list[TrackToScore], actors, follow_m: float = TRACK_FOLLOW_M,
                         parked_motion_m: float | None = None) -> TrackScores:
    """Every track against the simulator's actors (objects with ``id``, ``kind``, ``parked`` (stands still) and
    ``xy(t)``: (N,) simulator times -> (N, 2) ground-truth positions).

    A track follows the actor with the smallest median ground-plane distance between the track's observations and
    the actor's position at the observation times, when that median is below ``follow_m``; otherwise it is a false
    track. The track's state is right when it agrees with the actor's ground-truth motion extent over the track's
    time span (first to last observation) under the tracks' own rule: parked below ``parked_motion_m`` (8 m)."""
    from urbansg.core.scenegraph_config import TrackParams

    parked_motion_m = TrackParams().parked_motion_m if parked_motion_m is None else parked_motion_m
    actors = list(actors)
    tracks = [t for t in tracks]
    standing = [a for a in actors if a.parked]
    going = [a for a in actors if not a.parked]
    P = (np.array([np.asarray(a.xy(np.zeros(1)), float).reshape(-1, 2)[0] for a in standing]).reshape(-1, 2))
    followed, distance = [], []
    for lo, hi in _chunks([len(t.stamps) for t in tracks], 4000):  # moving actors at the stamps of a few tracks at once
        at = np.concatenate([np.asarray(t.stamps, float) for t in tracks[lo:hi]])
        M = np.stack([np.asarray(a.xy(at), float).reshape(-1, 2) for a in going]) if going else np.zeros((0, len(at), 2))
        a0 = 0
        for t in tracks[lo:hi]:
            xy = np.asarray(t.xy, float).reshape(-1, 2)
            a0, sl = a0 + len(xy), slice(a0, a0 + len(xy))
            best, d = _nearest(xy, M[:, sl], P, standing, going)
            followed.append(best if d < follow_m else None)
            if d < follow_m:
                distance.append(d)
    per_actor = Counter(a.id for a in followed if a is not None)
    per_pair = Counter((a.id, t.agent) for a, t in zip(followed, tracks) if a is not None)
    confusion = {"parked": {"parked": 0, "moving": 0}, "moving": {"parked": 0, "moving": 0}}
    for a, t in zip(followed, tracks):
        if a is None:
            continue
        stamps = np.asarray(t.stamps, float)
        truth = "parked" if actor_motion_m(a, float(stamps.min()), float(stamps.max())) < parked_motion_m else "moving"
        confusion[truth]["parked" if t.parked else "moving"] += 1
    kinds = Counter(a.kind for a in {a.id: a for a in followed if a is not None}.values())
    return TrackScores(len(tracks), len(distance), len(per_actor), sum(1 for n in per_actor.values() if n > 1),
                       len(per_pair), sum(1 for n in per_pair.values() if n > 1), confusion,
                       float(np.median(distance)) if distance else float("nan"),
                       tuple(None if a is None else a.id for a in followed), dict(sorted(kinds.items())))
