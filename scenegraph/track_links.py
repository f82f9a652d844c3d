"""Many tracks linked at once, with the links ``tracks.link_track`` gives one at a time.

A pose revision that moves the roads re-decides every track's link. Measuring each track against every road costs a
few array operations per road and track; here only the roads and intersections that can win are measured
(bounding boxes: a point is no nearer a polyline than that polyline's box, and a mean distance is at least the
smallest), the nearest bound first until the bound exceeds the best distance found, and each road is measured for
all the tracks that need it in one stacked operation, against only the segments that can be nearest each point.
The arithmetic per point and segment is ``tracks.point_polyline_distance``'s, and every mean is taken over the same
values in the same order, so distances and links are the same to the last bit (``tests/scenegraph/
test_sg_track_links.py``).
"""
from __future__ import annotations

from itertools import chain

import numpy as np
from scipy.spatial import cKDTree

from urbansg.core.scenegraph_config import TrackParams
from scenegraph.roads import RoadGraph
from scenegraph.tracks import Track, TrackLink, choose_link, link_samples

# bounds are compared with this slack, so that rounding never drops a road or intersection that could win
BOUND_SLACK_M = 1e-6


class PolylineDistance:
    """``tracks.point_polyline_distance`` to one polyline for many points, each point measured against the segments
    whose midpoint lies within its nearest midpoint's distance plus half the longest segment (the nearest segment is
    no farther than the nearest midpoint, which lies on a segment)."""

    def __init__(self, polyline: np.ndarray):
        line = np.asarray(polyline, dtype=float)[:, :2]
        self.single = line[0] if len(line) == 1 else None
        self.a, self.ab = line[:-1], line[1:] - line[:-1]
        self.ab2 = np.maximum(self.ab[:, 0] * self.ab[:, 0] + self.ab[:, 1] * self.ab[:, 1], 1e-12)
        self.half = float(np.sqrt((self.ab ** 2).sum(axis=1)).max() / 2) if len(self.ab) else 0.0
        self.tree = cKDTree(self.a + self.ab / 2) if len(self.ab) else None

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=float)[:, :2]
        if self.tree is None:
            d = xy - self.single
            return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
        upper, _ = self.tree.query(xy)
        hits = self.tree.query_ball_point(xy, upper + self.half + BOUND_SLACK_M)
        counts = np.fromiter((len(h) for h in hits), dtype=int, count=len(hits))
        seg = np.fromiter(chain.from_iterable(hits), dtype=int, count=int(counts.sum()))
        point = np.repeat(np.arange(len(xy)), counts)
        a, ab, p = self.a[seg], self.ab[seg], xy[point]
        # point_polyline_distance's einsum and norm, written out (two-term sums, no fused multiply-add)
        t = ((p[:, 0] - a[:, 0]) * ab[:, 0] + (p[:, 1] - a[:, 1]) * ab[:, 1]) / self.ab2[seg]
        c = np.clip(t, 0, 1)
        dx, dy = p[:, 0] - (a[:, 0] + c * ab[:, 0]), p[:, 1] - (a[:, 1] + c * ab[:, 1])
        return np.minimum.reduceat(np.sqrt(dx * dx + dy * dy), np.cumsum(counts) - counts)


class RoadIndex:
    """A road graph's roads (ground-plane boxes, one PolylineDistance each, made when first needed) and
    intersections, both in the graph's order, which breaks the link rule's ties."""

    def __init__(self, roads: RoadGraph):
        self.roads = roads
        self.junction_ids = list(roads.intersections)
        self.junction_xy = np.array([roads.intersections[i].position[:2] for i in self.junction_ids],
                                    dtype=float).reshape(-1, 2)
        self.road_ids = list(roads.roads)
        lines = [np.asarray(roads.roads[r].polyline, dtype=float)[:, :2] for r in self.road_ids]
        self.road_lo = np.array([line.min(axis=0) for line in lines]).reshape(-1, 2)
        self.road_hi = np.array([line.max(axis=0) for line in lines]).reshape(-1, 2)
        self._distances: dict[int, PolylineDistance] = {}

    def distance_to(self, k: int) -> PolylineDistance:
        """The distance to the k-th road."""
        if k not in self._distances:
            self._distances[k] = PolylineDistance(self.roads.roads[self.road_ids[k]].polyline)
        return self._distances[k]


class _Samples:
    """Every track's link samples stacked: track t's are ``xy[starts[t]:ends[t]]``."""

    def __init__(self, tracks: list[Track], params: TrackParams):
        parts = [link_samples(t, params)[:, :2] for t in tracks]
        lengths = np.array([len(p) for p in parts])
        self.xy = np.concatenate(parts)
        self.ends = np.cumsum(lengths)
        self.starts = self.ends - lengths

    def mean(self, values: np.ndarray, t: int) -> float:
        """The mean of track t's share of per-sample values (a contiguous slice: the sum of its own array)."""
        return float(values[self.starts[t]:self.ends[t]].mean())


def link_many(tracks: list[Track], roads: RoadGraph, params: TrackParams = TrackParams()) -> list[TrackLink | None]:
    """``link_track`` of every track."""
    if not tracks:
        return []
    index, samples = RoadIndex(roads), _Samples(tracks, params)
    reach = max(params.link_max_distance_m, params.intersection_link_radius_m) + BOUND_SLACK_M
    junctions = _junction_distances(samples, index, reach)
    streets = _street_distances(samples, index, reach, junctions, params)
    return [choose_link(t, j, s, params) for t, j, s in zip(tracks, junctions, streets)]


def _junction_distances(samples: _Samples, index: RoadIndex, reach: float) -> list[list[tuple[float, int]]]:
    """Per track, (mean distance, id) of the intersections within ``reach`` of its samples' box."""
    xy = samples.xy
    lo = np.minimum.reduceat(xy, samples.starts) - reach
    hi = np.maximum.reduceat(xy, samples.starts) + reach
    out: list[list] = [[] for _ in samples.starts]
    for k, junction_id in enumerate(index.junction_ids):
        p = index.junction_xy[k]
        near = np.flatnonzero(np.all((p >= lo) & (p <= hi), axis=1))
        if len(near):
            d = np.linalg.norm(xy - p, axis=1)
            for t in near:
                out[t].append((samples.mean(d, t), junction_id))
    return out


def _road_bounds(samples: _Samples, index: RoadIndex) -> np.ndarray:
    """(tracks, roads): the mean distance of each track's samples to each road's box, at most its mean distance."""
    xy = samples.xy[:, None]
    gap = np.maximum(np.maximum(index.road_lo[None] - xy, xy - index.road_hi[None]), 0.0)
    lengths = (samples.ends - samples.starts)[:, None]
    return np.add.reduceat(np.sqrt((gap ** 2).sum(axis=2)), samples.starts, axis=0) / lengths


def _street_distances(samples: _Samples, index: RoadIndex, reach: float, junctions: list,
                      params: TrackParams) -> list[list[tuple[float, int]]]:
    """Per track, (mean distance, road id) of the roads that can win its link, in the graph's order. In rounds:
    each open track's next road by bound, while that bound is within the best distance so far."""
    bounds = _road_bounds(samples, index)
    order = np.argsort(bounds, axis=1, kind="stable")
    best = [min([params.link_max_distance_m, *(d for d, _ in js)]) for js in junctions]
    # an intersection within the radius wins whatever the roads: nothing to measure for those
    open_ = [t for t, js in enumerate(junctions) if not (js and min(js)[0] <= params.intersection_link_radius_m)]
    measured: list[list] = [[] for _ in junctions]
    for rank in range(len(index.road_ids)):
        wanted: dict[int, list[int]] = {}
        for t in open_:
            k = int(order[t, rank])
            if bounds[t, k] <= reach and bounds[t, k] <= best[t] + BOUND_SLACK_M:
                wanted.setdefault(k, []).append(t)
        for k, ts in wanted.items():
            stacked = np.concatenate([samples.xy[samples.starts[t]:samples.ends[t]] for t in ts])
            d = index.distance_to(k)(stacked)
            offset = 0
            for t in ts:
                n = samples.ends[t] - samples.starts[t]
                mean = float(d[offset:offset + n].mean())
                offset += n
                measured[t].append((k, mean, index.road_ids[k]))
                best[t] = min(best[t], mean)
        open_ = [t for ts in wanted.values() for t in ts]
        if not open_:
            break
    return [[(d, r) for _, d, r in sorted(m)] for m in measured]
