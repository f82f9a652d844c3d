"""Dynamic tracks: observations keyed by (agent, camera, tracker instance id), split at jumps,
classified parked vs moving, and linked to the nearest road or intersection.

Definitions:
- a track is the observations of one key ordered by stamp (ties by position, so input order does not
  matter); a step of >= ``jump_m`` (30 m) between consecutive observations starts a new track segment
  (a tracker id re-used for another object, or a lost and re-found track);
- motion extent = the largest ground-plane distance between any two positions of the segment after dropping
  the ``motion_trim_fraction`` (20 %) of positions farthest from the segment's median position (a trimmed
  diameter: unlike path length it does not grow with position noise while the object stands still, and unlike
  the plain diameter one stray position - a partial view, background points in the box - does not make a parked
  car move; a moving object's ends are trimmed by at most that share of its path); parked when the extent <
  ``parked_motion_m`` (8 m), moving otherwise;
- a segment's label is the most frequent canonical label of its observations (ties alphabetically);
- linking: the mean ground-plane distance of up to ``link_samples`` evenly spread positions to each
  intersection (a point) and each road of any kind (its polyline: through, dead-end and free roads); the
  nearest intersection wins when within ``intersection_link_radius_m``, else the nearest road or
  intersection within ``link_max_distance_m``.
"""
from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Hashable, Iterable

import numpy as np
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import pdist

from urbansg.core.scenegraph_config import TrackParams
from scenegraph.roads import RoadGraph

PARKED = "parked"
MOVING = "moving"


@dataclass(frozen=True)
class DynamicObservation:
    agent: str
    camera: str
    instance_id: int  # tracker instance id (per agent and camera)
    stamp: float
    position: tuple[float, float, float]  # world frame at observation time
    label: str = ""  # canonical class
    obs_id: Hashable = None


@dataclass(frozen=True, eq=False)
class Track:
    key: tuple[str, int, str]  # (agent, tracker instance id, camera), as in CURB-OSG
    segment: int  # 0, 1, ... after jumps
    label: str
    stamps: np.ndarray  # (N,)
    positions: np.ndarray  # (N, 3)
    motion_m: float
    state: str  # PARKED | MOVING
    obs_ids: tuple = ()

    @property
    def track_id(self) -> tuple:
        return (*self.key, self.segment)


@dataclass(frozen=True)
class TrackSet:
    tracks: tuple[Track, ...]
    diagnostics: dict = field(default_factory=dict)


@dataclass(frozen=True)
class TrackLink:
    track_id: tuple
    kind: str  # "intersection" | "road"
    target: int  # intersection id or road id (``RoadGraph.intersections`` / ``RoadGraph.roads`` keys)
    distance_m: float


def motion_extent(positions: np.ndarray) -> float:
    """Diameter of the positions in the ground plane."""
    xy = np.asarray(positions, dtype=float)[:, :2]
    if len(xy) < 2:
        return 0.0
    if len(xy) > 50:  # the diameter's ends are hull vertices
        try:
            xy = xy[ConvexHull(xy).vertices]
        except QhullError:  # collinear: the ends are extremes in x or in y
            xy = xy[[xy[:, 0].argmin(), xy[:, 0].argmax(), xy[:, 1].argmin(), xy[:, 1].argmax()]]
    return float(pdist(xy).max()) if len(xy) > 1 else 0.0


def trimmed_motion_extent(positions: np.ndarray, trim_fraction: float) -> float:
    """``motion_extent`` of the positions left after dropping the ``trim_fraction`` farthest from their median
    (ground plane; ties kept; at least two positions stay)."""
    xy = np.asarray(positions, dtype=float)[:, :2]
    if len(xy) < 3 or trim_fraction <= 0:
        return motion_extent(xy)
    d = np.linalg.norm(xy - np.median(xy, axis=0), axis=1)
    keep = max(2, int(np.ceil(len(xy) * (1.0 - trim_fraction))))
    return motion_extent(xy[d <= np.sort(d)[keep - 1]])


def build_tracks(observations: Iterable[DynamicObservation], params: TrackParams = TrackParams()) -> TrackSet:
    by_key: dict[tuple, list[DynamicObservation]] = defaultdict(list)
    for ob in observations:
        by_key[(ob.agent, int(ob.instance_id), ob.camera)].append(ob)
    tracks, jumps = [], 0
    for key in sorted(by_key):
        obs = sorted(by_key[key], key=lambda o: (o.stamp, o.position))
        pos = np.array([o.position for o in obs], dtype=float)
        steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        cuts = [0, *(np.flatnonzero(steps >= params.jump_m) + 1), len(obs)]
        jumps += len(cuts) - 2
        for segment, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
            part = obs[a:b]
            extent = trimmed_motion_extent(pos[a:b], params.motion_trim_fraction)
            labels = Counter(o.label for o in part)
            label = min(labels, key=lambda lab: (-labels[lab], lab))
            tracks.append(Track(key, segment, label, np.array([o.stamp for o in part]), pos[a:b].copy(), extent,
                                PARKED if extent < params.parked_motion_m else MOVING, tuple(o.obs_id for o in part)))
    n_parked = sum(t.state == PARKED for t in tracks)
    return TrackSet(tuple(tracks), {"keys": len(by_key), "jumps": jumps, "tracks": len(tracks),
                                    "parked": n_parked, "moving": len(tracks) - n_parked})


def point_polyline_distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Ground-plane distance of each point to a polyline."""
    a, b = line[:-1, :2], line[1:, :2]
    if len(a) == 0:
        return np.linalg.norm(points[:, :2] - line[0, :2], axis=1)
    ab = b - a
    t = np.einsum("pij,ij->pi", points[:, None, :2] - a[None], ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    nearest = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :2] - nearest, axis=2).min(axis=1)


@lru_cache(maxsize=4096)
def _sample_indices(n: int, samples: int) -> np.ndarray:
    """Up to ``samples`` evenly spread indices of n positions (the same few lengths come up again and again)."""
    return np.unique(np.linspace(0, n - 1, min(samples, n)).astype(int))


def link_samples(track: Track, params: TrackParams) -> np.ndarray:
    """The positions of a track its link is measured from."""
    return track.positions[_sample_indices(len(track.positions), params.link_samples)]


def junction_distance(pts: np.ndarray, roads: RoadGraph, intersection_id: int) -> tuple[float, int]:
    """(mean ground-plane distance of ``pts`` to the intersection, its id)."""
    i = roads.intersections[intersection_id]
    return float(np.linalg.norm(pts[:, :2] - np.array(i.position[:2]), axis=1).mean()), i.intersection_id


def choose_link(track: Track, junctions: list, streets: list, params: TrackParams) -> TrackLink | None:
    """The link rule over (mean distance, id) of intersections and roads, each list in the graph's order."""
    options = [(d, "intersection", t) for d, t in junctions] + [(d, "road", t) for d, t in streets]
    if not options:
        return None
    if junctions and min(junctions)[0] <= params.intersection_link_radius_m:
        d, target = min(junctions)
        return TrackLink(track.track_id, "intersection", target, d)
    d, kind, target = min(options, key=lambda o: o[0])
    return TrackLink(track.track_id, kind, target, d) if d <= params.link_max_distance_m else None


def link_track(track: Track, roads: RoadGraph, params: TrackParams = TrackParams()) -> TrackLink | None:
    """One track measured against every road and intersection (``track_links.link_many``: many, the same links)."""
    pts = link_samples(track, params)
    junctions = [junction_distance(pts, roads, i) for i in roads.intersections]
    streets = [(float(point_polyline_distance(pts, r.polyline).mean()), road_id) for road_id, r in roads.roads.items()]
    return choose_link(track, junctions, streets, params)

