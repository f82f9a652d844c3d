"""Which road or intersection a static object lies on: the rule of ``tracks.link_track`` for single points.

The nearest intersection wins when within ``intersection_link_radius_m``; else the nearest road of any kind
(through, dead-end or free; ground-plane distance to its polyline) or intersection within
``link_max_distance_m``; else no link.
Vectorised over many points (a loop closure relinks the whole map): road segments are found through a
k-d tree over their midpoints (a segment within r of a point has its midpoint within r + half its length).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from urbansg.core.scenegraph_config import TrackParams
from scenegraph.roads import RoadGraph


@dataclass(frozen=True)
class PointLink:
    kind: str  # "intersection" | "road"
    target: int  # intersection id or road id (``RoadGraph.intersections`` / ``RoadGraph.roads`` keys)
    distance_m: float


class RoadLinker:
    def __init__(self, graph: RoadGraph, params: TrackParams = TrackParams()):
        self.params = params
        self.junction_ids = sorted(graph.intersections)
        self.junction_xy = np.array([graph.intersections[i].position[:2] for i in self.junction_ids]).reshape(-1, 2)
        a, b, owner = [], [], []
        self.road_ids = sorted(graph.roads)
        for k, road_id in enumerate(self.road_ids):
            line = np.asarray(graph.roads[road_id].polyline, dtype=float)[:, :2]
            if len(line) == 1:
                line = np.vstack([line, line])
            a.append(line[:-1])
            b.append(line[1:])
            owner += [k] * (len(line) - 1)
        self.a = np.vstack(a) if a else np.zeros((0, 2))
        self.b = np.vstack(b) if b else np.zeros((0, 2))
        self.owner = np.array(owner, dtype=int)
        self.half = float(np.linalg.norm(self.b - self.a, axis=1).max() / 2) if len(self.a) else 0.0
        self._junctions = cKDTree(self.junction_xy) if len(self.junction_xy) else None
        self._mids = cKDTree((self.a + self.b) / 2) if len(self.a) else None

    def _nearest_junction(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._junctions is None:
            return np.full(len(xy), np.inf), np.zeros(len(xy), dtype=int)
        return self._junctions.query(xy)

    def _nearest_road(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, road index) of the nearest road within link_max_distance_m (inf, -1 otherwise)."""
        dist, road = np.full(len(xy), np.inf), np.full(len(xy), -1)
        if self._mids is None:
            return dist, road
        hits = self._mids.query_ball_point(xy, self.params.link_max_distance_m + self.half)
        counts = np.array([len(h) for h in hits])
        if counts.sum() == 0:
            return dist, road
        point = np.repeat(np.arange(len(xy)), counts)
        seg = np.concatenate([np.asarray(h, dtype=int) for h in hits if h])
        ab = self.b[seg] - self.a[seg]
        t = np.einsum("ij,ij->i", xy[point] - self.a[seg], ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
        d = np.linalg.norm(xy[point] - (self.a[seg] + np.clip(t, 0, 1)[:, None] * ab), axis=1)
        order = np.lexsort((self.owner[seg], d, point))  # per point: smallest distance first (ties: lower road)
        first = order[np.r_[True, point[order][1:] != point[order][:-1]]]
        dist[point[first]], road[point[first]] = d[first], self.owner[seg[first]]
        return dist, road

    def link(self, positions) -> list[PointLink | None]:
        xy = np.asarray(positions, dtype=float).reshape(-1, 3)[:, :2]
        if len(xy) == 0:
            return []
        dj, ij = self._nearest_junction(xy)
        dr, ir = self._nearest_road(xy)
        out: list[PointLink | None] = []
        for k in range(len(xy)):
            if dj[k] <= self.params.intersection_link_radius_m or (dj[k] <= dr[k] and
                                                                    dj[k] <= self.params.link_max_distance_m):
                out.append(PointLink("intersection", self.junction_ids[int(ij[k])], float(dj[k])))
            elif dr[k] <= self.params.link_max_distance_m:
                out.append(PointLink("road", self.road_ids[int(ir[k])], float(dr[k])))
            else:
                out.append(None)
        return out
