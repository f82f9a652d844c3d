"""Metrics of the agent against simulator ground truth (used by bench/agent.py and the tests).

Ground truth (``Frame.gt_T_world_lidar``, the world's objects and actors) is read here only, never
by the pipeline.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.vocabulary import kind_of
from urbansg.core.geometry import inverse, transform_points

# sim object kinds -> agent vocabulary kinds (parked cars are cars to the detector; not static here)
SIM_STATIC_KINDS = {"tree": "tree", "pole": "pole", "traffic_sign": "traffic sign", "traffic_light": "traffic light"}


@dataclass(frozen=True)
class Drift:
    distance_m: float
    end_error_m: float
    percent: float  # end error / distance travelled, in %


def endpoint_drift(T_odom_lidar: list[np.ndarray], gt_T_world_lidar: list[np.ndarray]) -> Drift:
    """Translation error of the last pose after aligning the first (both start at the same pose)."""
    gt = [inverse(gt_T_world_lidar[0]) @ T for T in gt_T_world_lidar]
    est = [inverse(T_odom_lidar[0]) @ T for T in T_odom_lidar]
    distance = float(sum(np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(gt[:-1], gt[1:])))
    error = float(np.linalg.norm((inverse(gt[-1]) @ est[-1])[:3, 3]))
    return Drift(distance, error, 100.0 * error / distance if distance > 0 else float("nan"))


@dataclass(frozen=True)
class PrecisionRecall:
    true_positives: int
    observations: int
    found: int  # visible ground-truth objects matched by at least one observation
    visible: int

    @property
    def precision(self) -> float:
        return self.true_positives / self.observations if self.observations else float("nan")

    @property
    def recall(self) -> float:
        return self.found / self.visible if self.visible else float("nan")


def static_precision_recall(observed: list[tuple[str, np.ndarray]], objects, visible_ids: set[int],
                            match_m: float = 1.5) -> PrecisionRecall:
    """``observed``: (label, world-frame centre). An observation is right when a ground-truth object
    of the same kind lies within ``match_m`` (x-y distance; the centre of a tree's points is offset
    from its box centre, so boxes are compared loosely)."""
    statics = [o for o in objects if o.kind in SIM_STATIC_KINDS]
    centres = np.array([o.center[:2] for o in statics]).reshape(-1, 2)
    kinds = np.array([SIM_STATIC_KINDS[o.kind] for o in statics])
    found, tp = set(), 0
    for label, centre in observed:
        same = np.flatnonzero(kinds == kind_of(label))
        if len(same) == 0:
            continue
        d = np.linalg.norm(centres[same] - centre[:2], axis=1)
        if d.min() <= match_m:
            tp += 1
            found.add(statics[same[d.argmin()]].id)
    visible = {o.id for o in statics if o.id in visible_ids}
    return PrecisionRecall(tp, len(observed), len(found & visible), len(visible))


def identity_switches(sightings: list[tuple[int, str, int, int]]) -> tuple[int, int]:
    """(switches, matched sightings) from (frame index, camera, ground-truth id, track id) tuples:
    a switch is a ground-truth object whose track id differs from its previous sighting's."""
    last: dict[tuple[str, int], int] = {}
    switches = 0
    for _, camera, gt_id, track in sorted(sightings):
        key = (camera, gt_id)
        switches += key in last and last[key] != track
        last[key] = track
    return switches, len(sightings)


def nearest_actor(sim, t: float, world_xy: np.ndarray, max_m: float = 3.0) -> int | None:
    """Id of the moving actor nearest to a world x-y position at time t (None beyond max_m)."""
    if not sim.world.actors:
        return None
    xy, _ = sim.caster.actors.states(t)
    d = np.linalg.norm(np.asarray(xy) - world_xy[:2], axis=1)
    return int(sim.world.actors[int(d.argmin())].id) if d.min() <= max_m else None


def to_world(gt_T_world_lidar: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return transform_points(gt_T_world_lidar, np.atleast_2d(xyz))
