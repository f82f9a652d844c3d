"""Roads and intersections from all agents' trajectories (world frame, z up; the ground plane is x-y).

Path disfluency (exact definition). Each trajectory is resampled by arc length every ``resample_m``
(so stops and frame rates do not matter). For resampled pose i, its path section is the contiguous
run of poses around i that stay within ``disfluency_radius_m`` (25 m) of it, from pose a to pose b.
    disfluency_i = |heading(b) - heading(a)| / pi   (wrapped to [0, pi]; 0 straight, 1 U-turn)
where heading is the ground-plane travel direction (chord from pose i-2 to i+2 of the resampled path): how
far the path turns between entering and leaving the 25 m neighbourhood. Poses whose section does not
reach ``min_leg_fraction`` x radius on both sides (path ends) get 0. The values are smoothed by a
centred moving average of ``smoothing_window`` (6) poses; a turn point is a pose with smoothed
disfluency > ``turn_threshold`` (0.4), i.e. the path turns by more than 72 degrees within 25 m.
Why not 1 - chord/arc over the section: a sharp 90-degree corner gives only 1 - sqrt(2)/2 = 0.29 and
a rounded one less, so the paper's threshold 0.4 would miss right-angle turns.

Intersections: DBSCAN (eps 15 m, min_samples 2) over the ground-plane turn points of every agent;
an intersection is a cluster, placed at the component-wise median of its turn points (a turn's run
of turn points is L-shaped: its mean lies inside the corner, its median at the corner).
Roads: each trajectory visits the intersections it passes within ``visit_radius_m`` of; consecutive
distinct visits give an undirected edge, de-duplicated across agents and directions (loops back to
the same intersection are dropped). A road's polyline is its shortest traversal.
Identities: ``match_intersections`` keeps an old id for the nearest new centroid within
``match_radius_m`` (one to one, optimal assignment), so a recomputation is a diff, not churn.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import networkx as nx
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from scenegraph.config import RoadParams
from scenegraph.dbscan import dbscan


@dataclass(frozen=True)
class Intersection:
    intersection_id: int
    position: tuple[float, float, float]
    n_turn_points: int
    agents: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class Road:
    ends: tuple[int, int]  # intersection ids, smaller first
    length_m: float  # of the shortest traversal
    polyline: np.ndarray  # (K, 3) from ends[0] to ends[1]
    traversals: int
    agents: tuple[str, ...]


@dataclass(frozen=True)
class IntersectionDiff:
    ids: tuple[int, ...]  # id given to each new position, in input order
    moved: dict[int, tuple[tuple, tuple]]  # id -> (old position, new position)
    unchanged: tuple[int, ...]
    created: dict[int, tuple]
    deleted: tuple[int, ...]


@dataclass(frozen=True, eq=False)
class RoadGraph:
    intersections: dict[int, Intersection]
    roads: dict[tuple[int, int], Road]
    turn_points: np.ndarray  # (T, 3)
    turn_point_agents: tuple[str, ...]
    diff: IntersectionDiff
    roads_added: tuple[tuple[int, int], ...]
    roads_removed: tuple[tuple[int, int], ...]
    diagnostics: dict = field(default_factory=dict)

    def to_networkx(self) -> nx.Graph:
        g = nx.Graph()
        for i in self.intersections.values():
            g.add_node(i.intersection_id, position=i.position)
        for r in self.roads.values():
            g.add_edge(*r.ends, length=r.length_m, traversals=r.traversals)
        return g


def resample_path(positions: np.ndarray, step: float) -> np.ndarray:
    """Poses every ``step`` metres of ground-plane arc length (linear interpolation)."""
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    if len(p) < 2:
        return p.copy()
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))])
    q = np.arange(0.0, s[-1] + 1e-9, step)
    return np.column_stack([np.interp(q, s, p[:, k]) for k in range(3)])


def _sections(xy: np.ndarray, radius: float, step: float, block: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """First and last index of the contiguous run within ``radius`` of each pose (at most
    4 x radius of arc each way: a path circling inside the radius is cut there)."""
    n = len(xy)
    offsets = np.arange(1, max(1, int(math.ceil(4 * radius / step))) + 1)
    first, last = np.arange(n), np.arange(n)
    for lo in range(0, n, block):  # bounded memory on long trajectories
        idx = np.arange(lo, min(lo + block, n))
        for sign, out in ((-1, first), (1, last)):
            other = idx[:, None] + sign * offsets[None]
            valid = (other >= 0) & (other < n)
            near = np.linalg.norm(xy[np.clip(other, 0, n - 1)] - xy[idx, None], axis=2) <= radius
            reach = np.cumprod(valid & near, axis=1).sum(axis=1)  # contiguous offsets still inside
            out[idx] = idx + sign * reach
    return first, last


def path_disfluency(resampled: np.ndarray, params: RoadParams = RoadParams()) -> np.ndarray:
    """Raw disfluency per resampled pose (module docstring)."""
    xy = resampled[:, :2]
    if len(xy) < 3:
        return np.zeros(len(xy))
    idx = np.arange(len(xy))
    d = xy[np.minimum(idx + 2, len(xy) - 1)] - xy[np.maximum(idx - 2, 0)]  # a chord of 4 steps: less noise
    heading = np.arctan2(d[:, 1], d[:, 0])
    a, b = _sections(xy, params.disfluency_radius_m, params.resample_m)
    turn = np.abs((heading[b] - heading[a] + math.pi) % (2 * math.pi) - math.pi) / math.pi
    min_leg = params.min_leg_fraction * params.disfluency_radius_m
    legs_ok = (np.linalg.norm(xy - xy[a], axis=1) >= min_leg) & (np.linalg.norm(xy[b] - xy, axis=1) >= min_leg)
    return np.where(legs_ok, turn, 0.0)


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average; near the ends, the mean of the samples that exist."""
    if window <= 1 or len(values) == 0:
        return np.asarray(values, dtype=float)
    kernel, n, start = np.ones(window), len(values), (window - 1) // 2
    total = np.convolve(values, kernel, "full")[start:start + n]
    count = np.convolve(np.ones(n), kernel, "full")[start:start + n]
    return total / count


def turn_points(positions: np.ndarray, params: RoadParams = RoadParams()) -> tuple[np.ndarray, np.ndarray]:
    """(turn points (T, 3), smoothed disfluency of the resampled path) of one trajectory."""
    path = resample_path(positions, params.resample_m)
    score = smooth(path_disfluency(path, params), params.smoothing_window)
    return path[score > params.turn_threshold], score


def match_intersections(previous: Mapping[int, tuple], positions: np.ndarray, params: RoadParams = RoadParams(),
                        next_id: int | None = None) -> IntersectionDiff:
    """Give each new position the id of an old intersection within ``match_radius_m`` (optimal one-to-one
    assignment on ground-plane distance), or a new id; the old ones left over are deleted."""
    new = np.asarray(positions, dtype=float).reshape(-1, 3)
    old_ids = sorted(previous)
    old = np.array([previous[i] for i in old_ids], dtype=float).reshape(-1, 3)
    next_id = max([next_id or 1, *(i + 1 for i in old_ids)])
    assigned: dict[int, int] = {}  # new index -> old id
    if len(old) and len(new):
        for old_k, new_k in _gated_assignment(old[:, :2], new[:, :2], params.match_radius_m):
            assigned[new_k] = old_ids[old_k]
    ids, moved, unchanged, created = [], {}, [], {}
    for k, p in enumerate(new):
        pos = tuple(float(v) for v in p)
        if k in assigned:
            oid = assigned[k]
            before = tuple(float(v) for v in previous[oid])
            if math.dist(before, pos) > params.moved_tolerance_m:
                moved[oid] = (before, pos)
            else:
                unchanged.append(oid)
        else:
            oid, next_id = next_id, next_id + 1
            created[oid] = pos
        ids.append(oid)
    deleted = tuple(i for i in old_ids if i not in set(assigned.values()))
    return IntersectionDiff(tuple(ids), moved, tuple(sorted(unchanged)), created, deleted)


def _gated_assignment(a: np.ndarray, b: np.ndarray, radius: float) -> list[tuple[int, int]]:
    """Min-cost one-to-one pairs closer than ``radius``, solved per connected group of candidate pairs."""
    pairs = cKDTree(a).query_ball_tree(cKDTree(b), radius)
    g = nx.Graph()
    g.add_edges_from((("a", i), ("b", j)) for i, js in enumerate(pairs) for j in js)
    out = []
    for comp in nx.connected_components(g):
        ia = sorted(i for side, i in comp if side == "a")
        ib = sorted(j for side, j in comp if side == "b")
        cost = np.linalg.norm(a[ia][:, None] - b[ib][None], axis=2)
        cost[cost > radius] = 1e9
        for r, c in zip(*linear_sum_assignment(cost)):
            if cost[r, c] <= radius:
                out.append((ia[r], ib[c]))
    return out


def _visits(path: np.ndarray, centres: np.ndarray, radius: float) -> list[tuple[int, int, int]]:
    """Runs of consecutive resampled poses near one intersection: (intersection index, first, last)."""
    if len(centres) == 0 or len(path) == 0:
        return []
    dist, idx = cKDTree(centres[:, :2]).query(path[:, :2])
    label = np.where(dist <= radius, idx, -1)
    runs = []
    for i, lab in enumerate(label):
        if lab < 0:
            continue
        if runs and runs[-1][0] == lab and runs[-1][2] == i - 1:
            runs[-1] = (lab, runs[-1][1], i)
        else:
            runs.append((int(lab), i, i))
    return runs


def _roads(paths: Mapping[str, np.ndarray], ids: list[int], centres: np.ndarray,
           params: RoadParams) -> tuple[dict[tuple[int, int], Road], int]:
    found: dict[tuple[int, int], list] = {}
    loops = 0
    for agent in sorted(paths):
        path = paths[agent]
        runs = _visits(path, centres, params.visit_radius_m)
        for (ka, _, end_a), (kb, start_b, _) in zip(runs[:-1], runs[1:]):
            if ka == kb:
                loops += 1
                continue
            line = np.vstack([centres[ka], path[end_a:start_b + 1], centres[kb]])
            ends = (ids[ka], ids[kb])
            if ends[0] > ends[1]:
                ends, line = ends[::-1], line[::-1]
            length = float(np.sum(np.linalg.norm(np.diff(line[:, :2], axis=0), axis=1)))
            found.setdefault(ends, []).append((length, agent, line))
    roads = {}
    for ends, trips in found.items():
        length, _, line = min(trips, key=lambda t: (t[0], t[1]))
        step = max(1, int(round(params.road_polyline_step_m / params.resample_m)))
        poly = np.vstack([line[:-1:step], line[-1:]]) if len(line) > 2 else line
        roads[ends] = Road(ends, length, poly, len(trips), tuple(sorted({t[1] for t in trips})))
    return roads, loops


def build_road_graph(trajectories: Mapping[str, np.ndarray], params: RoadParams = RoadParams(),
                     previous: RoadGraph | None = None) -> RoadGraph:
    """Intersections and roads of all agents' trajectories (agent -> (N, 3) ordered world positions);
    with ``previous``, intersection ids are kept where the new centroids match the old ones."""
    paths = {a: resample_path(p, params.resample_m) for a, p in trajectories.items()}
    points, owners = [], []
    for agent in sorted(trajectories):
        pts, _ = turn_points(trajectories[agent], params)
        points.append(pts)
        owners += [agent] * len(pts)
    pts = np.vstack(points) if points else np.zeros((0, 3))
    labels = dbscan(pts[:, :2], params.dbscan_eps_m, params.dbscan_min_samples)
    clusters = sorted(set(labels) - {-1})
    centres = np.array([np.median(pts[labels == c], axis=0) for c in clusters]).reshape(-1, 3)
    old = {i.intersection_id: i.position for i in previous.intersections.values()} if previous else {}
    next_id = previous.diagnostics.get("next_id", 1) if previous else 1  # deleted ids are never reused
    diff = match_intersections(old, centres, params, next_id)
    intersections = {}
    for k, c in enumerate(clusters):
        members = labels == c
        agents = tuple(sorted({owners[j] for j in np.flatnonzero(members)}))
        intersections[diff.ids[k]] = Intersection(diff.ids[k], tuple(float(v) for v in centres[k]),
                                                  int(members.sum()), agents)
    roads, loops = _roads(paths, list(diff.ids), centres, params)
    before = set(previous.roads) if previous else set()
    diagnostics = {"resampled_poses": {a: len(p) for a, p in paths.items()}, "turn_points": len(pts),
                   "noise_turn_points": int((labels == -1).sum()), "loops_dropped": loops,
                   "next_id": max([next_id, *(i + 1 for i in diff.ids), *(i + 1 for i in old)])}
    return RoadGraph(intersections, roads, pts, tuple(owners), diff, tuple(sorted(set(roads) - before)),
                     tuple(sorted(before - set(roads))), diagnostics)
