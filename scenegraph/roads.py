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

Roads (exact definition). A road is a driven street: a piece of some agent's resampled path between
two places where the street ends, with a polyline and its length.
- A trajectory visits the intersections it passes within ``visit_radius_m``; the visits cut it into
  pieces. A piece between two distinct intersections is a *through* road (``ends`` = both ids, smaller
  first; polyline from centre to centre). A piece back to the same intersection is dropped (a loop).
- The piece before the first and after the last visit is a *dead-end* road from that intersection to
  the trajectory's start or end (``ends`` = (id, None); polyline from the centre to the free end),
  when the path goes at least ``free_end_min_m`` beyond the visit radius (a drive that starts or stops
  inside an intersection adds nothing). Its *arm* is the heading from the centre to the first polyline
  vertex outside the visit radius.
- A trajectory that visits no intersection is a *free* road (``ends`` = (None, None)) when it is at
  least ``min_free_road_m`` (50 m) long.
De-duplication across agents and directions: through roads by their ends (polyline: the shortest
traversal); dead-end pieces join the through road, else each other, whose arm at the same intersection
is within ``arm_tolerance_deg`` (polyline: the longest traversal, i.e. all of the street that was
driven); free pieces join any road their resampled vertices lie on (median distance within
``road_merge_m``), else each other.
Identities: ``match_intersections`` keeps an old id for the nearest new centroid within
``match_radius_m`` (one to one, optimal assignment), so a recomputation is a diff, not churn. Roads get
integer ids by ``match_roads``: a through road keeps the id of the old road with the same ends; every
other road the id of the old road it lies along (median vertex distance of the shorter to the longer
polyline within ``road_match_m``, optimal one to one), so a dead end that grows with the drive, turns
into a through road when a new intersection appears, or moves under a pose revision keeps its id.
Ids of deleted intersections and roads are never reused.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Mapping

import networkx as nx
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from urbansg.core.scenegraph_config import RoadParams
from scenegraph.dbscan import dbscan


@dataclass(frozen=True)
class Intersection:
    intersection_id: int
    position: tuple[float, float, float]
    n_turn_points: int
    agents: tuple[str, ...]


THROUGH, DEAD_END, FREE = "through", "dead_end", "free"


@dataclass(frozen=True, eq=False)
class Road:
    road_id: int  # stable across recomputations (module docstring)
    ends: tuple[int | None, int | None]  # intersection ids; through: smaller first; None = a free end, last
    length_m: float  # ground-plane length of the chosen traversal
    polyline: np.ndarray  # (K, 3) from ends[0] to ends[1] (or to the free end)
    traversals: int
    agents: tuple[str, ...]

    @property
    def kind(self) -> str:
        return {2: THROUGH, 1: DEAD_END, 0: FREE}[sum(e is not None for e in self.ends)]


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
    roads: dict[int, Road]  # by road id
    turn_points: np.ndarray  # (T, 3)
    turn_point_agents: tuple[str, ...]
    diff: IntersectionDiff
    roads_added: tuple[int, ...]  # road ids
    roads_removed: tuple[int, ...]
    diagnostics: dict = field(default_factory=dict)

    def to_networkx(self) -> nx.Graph:
        """The intersections, connected by the through roads (dead-end and free roads join no two nodes)."""
        g = nx.Graph()
        for i in self.intersections.values():
            g.add_node(i.intersection_id, position=i.position)
        for r in self.roads.values():
            if r.kind == THROUGH:
                g.add_edge(*r.ends, length=r.length_m, traversals=r.traversals, road_id=r.road_id)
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


@dataclass(frozen=True, eq=False)
class _Piece:
    """One agent's traversal of one street, before de-duplication."""
    ends: tuple[int | None, int | None]
    line: np.ndarray  # (K, 3) from ends[0]
    length: float
    agent: str


def polyline_length(line: np.ndarray) -> float:
    """Ground-plane length."""
    return float(np.sum(np.linalg.norm(np.diff(np.asarray(line, dtype=float)[:, :2], axis=0), axis=1)))


def arm_heading(line: np.ndarray, radius: float) -> float:
    """Heading (rad) from ``line[0]`` (an intersection centre) to the first vertex farther than ``radius``
    (the last vertex when none is): the street's direction where it leaves the intersection."""
    d = np.linalg.norm(line[:, :2] - line[0, :2], axis=1)
    k = int(np.argmax(d > radius)) if (d > radius).any() else len(line) - 1
    v = line[k, :2] - line[0, :2]
    return math.atan2(v[1], v[0])


def _angle(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def _densify(line: np.ndarray, step: float) -> np.ndarray:
    """Ground-plane vertices at most ``step`` apart along the polyline."""
    xy = np.asarray(line, dtype=float)[:, :2]
    if len(xy) < 2:
        return xy
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    q = np.linspace(0.0, s[-1], max(2, int(math.ceil(s[-1] / step)) + 1))
    return np.column_stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])])


def _distances_to(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Ground-plane distance of each point (P, 2) to a polyline."""
    xy = np.asarray(line, dtype=float)[:, :2]
    if len(xy) == 1:
        return np.linalg.norm(points - xy[0], axis=1)
    a, ab = xy[:-1], np.diff(xy, axis=0)
    t = np.einsum("pij,ij->pi", points[:, None] - a[None], ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    return np.linalg.norm(points[:, None] - (a[None] + np.clip(t, 0, 1)[..., None] * ab[None]), axis=2).min(axis=1)


def lies_along(line: np.ndarray, other: np.ndarray, step: float = 2.0) -> float:
    """Median ground-plane distance of ``line``'s vertices (every ``step`` m) to ``other``: small when most of
    ``line`` runs along ``other`` (a prefix, a part, the same street under pose noise)."""
    return float(np.median(_distances_to(_densify(line, step), other)))


def _overlap(a: np.ndarray, b: np.ndarray) -> float:
    """``lies_along`` of the shorter polyline against the longer (symmetric)."""
    return lies_along(a, b) if polyline_length(a) <= polyline_length(b) else lies_along(b, a)


def _with_end(path: np.ndarray, trajectory: np.ndarray) -> np.ndarray:
    """The resampled path up to the trajectory's true last pose (resampling drops a tail shorter than a step)."""
    last = np.asarray(trajectory, dtype=float).reshape(-1, 3)[-1:]
    return np.vstack([path, last]) if len(path) and np.linalg.norm(path[-1, :2] - last[0, :2]) > 1e-6 else path


def _pieces(agent: str, path: np.ndarray, ids: list[int], centres: np.ndarray,
            params: RoadParams) -> tuple[list[_Piece], int]:
    """The streets one path drives (module docstring) and the number of loops dropped."""
    runs = _visits(path, centres, params.visit_radius_m)
    if not runs:
        length = polyline_length(path)
        return ([_Piece((None, None), path, length, agent)] if length >= params.min_free_road_m else []), 0
    out, loops = [], 0
    for (ka, _, end_a), (kb, start_b, _) in zip(runs[:-1], runs[1:]):
        if ka == kb:
            loops += 1
            continue
        line = np.vstack([centres[ka], path[end_a:start_b + 1], centres[kb]])
        ends = (ids[ka], ids[kb])
        if ends[0] > ends[1]:
            ends, line = ends[::-1], line[::-1]
        out.append(_Piece(ends, line, polyline_length(line), agent))
    (k_first, first, _), (k_last, _, last) = runs[0], runs[-1]
    for k, beyond in ((k_first, path[:first + 1][::-1]), (k_last, path[last:])):  # both away from the centre
        if polyline_length(beyond) >= params.free_end_min_m:
            line = np.vstack([centres[k], beyond])
            out.append(_Piece((ids[k], None), line, polyline_length(line), agent))
    return out, loops


def _representative(group: list[_Piece]) -> _Piece:
    """The traversal that gives the road its ends and polyline: among the pieces with the most intersection
    ends, a through road's shortest (the street itself, no detour) or a dead end's longest (all that was driven)."""
    n_ends = max(sum(e is not None for e in p.ends) for p in group)
    best = [p for p in group if sum(e is not None for e in p.ends) == n_ends]
    if n_ends == 2:
        return min(best, key=lambda p: (p.length, p.agent))
    return min(best, key=lambda p: (-p.length, p.agent))


def _angular_clusters(items: list[tuple[float, _Piece]], tol: float) -> list[list[_Piece]]:
    """Single-linkage clusters of headings on the circle (neighbours within ``tol``)."""
    items = sorted(items, key=lambda t: (t[0], t[1].agent, t[1].length))
    n = len(items)
    gaps = [(items[(k + 1) % n][0] - items[k][0]) % (2 * math.pi) for k in range(n)]
    cuts = [k for k in range(n) if gaps[k] > tol]
    if not cuts:
        return [[p for _, p in items]]
    order = [items[(cuts[-1] + 1 + j) % n] for j in range(n)]  # start after a gap, so no cluster wraps
    cut_at = {(k - cuts[-1] - 1) % n for k in cuts}
    clusters, current = [], []
    for j, (_, p) in enumerate(order):
        current.append(p)
        if j in cut_at:
            clusters.append(current)
            current = []
    return clusters


def _group(pieces: list[_Piece], params: RoadParams) -> list[list[_Piece]]:
    """De-duplicate the pieces of all agents into streets (module docstring); deterministic for a set of pieces."""
    radius, tol = params.visit_radius_m, math.radians(params.arm_tolerance_deg)
    pieces = sorted(pieces, key=lambda p: (tuple(-1 if e is None else e for e in p.ends), p.agent, p.length))
    through: dict[tuple, list[_Piece]] = {}
    for p in pieces:
        if None not in p.ends:
            through.setdefault(p.ends, []).append(p)
    groups = [through[e] for e in sorted(through)]
    arms: dict[int, list[tuple[float, int]]] = {}
    for g, group in enumerate(groups):
        line = _representative(group).line
        arms.setdefault(group[0].ends[0], []).append((arm_heading(line, radius), g))
        arms.setdefault(group[0].ends[1], []).append((arm_heading(line[::-1], radius), g))
    dead: dict[int, list[tuple[float, _Piece]]] = {}
    for p in pieces:
        if p.ends[0] is not None and p.ends[1] is None:
            h = arm_heading(p.line, radius)
            near = [(_angle(h, a), g) for a, g in arms.get(p.ends[0], []) if _angle(h, a) <= tol]
            if near:  # the start of a through street, driven without reaching its other end
                groups[min(near)[1]].append(p)
            else:
                dead.setdefault(p.ends[0], []).append((h, p))
    for iid in sorted(dead):
        groups += _angular_clusters(dead[iid], tol)
    lines = [_representative(g).line for g in groups]
    free = [p for p in pieces if p.ends == (None, None)]
    near: dict[int, list[tuple[float, int]]] = {}
    for k, g in _box_pairs([p.line for p in free], lines, params.road_merge_m):
        d = lies_along(free[k].line, lines[g])
        if d <= params.road_merge_m:
            near.setdefault(k, []).append((d, g))
    loose = []
    for k, p in enumerate(free):
        if k in near:  # part of a street that another drive connected to an intersection
            groups[min(near[k])[1]].append(p)
        else:
            loose.append(p)
    same = nx.Graph()
    same.add_nodes_from(range(len(loose)))
    same.add_edges_from((i, j) for i, j in _box_pairs([p.line for p in loose], [p.line for p in loose],
                                                      params.road_merge_m)
                        if i < j and _overlap(loose[i].line, loose[j].line) <= params.road_merge_m)
    groups += [[loose[k] for k in sorted(c)] for c in sorted(nx.connected_components(same), key=min)]
    return groups


def _box_pairs(a: list[np.ndarray], b: list[np.ndarray], margin: float) -> list[tuple[int, int]]:
    """Index pairs of polylines whose ground-plane bounding boxes come within ``margin``: a cheap, vectorised
    gate before the distance computations."""
    if not a or not b:
        return []
    lo_a, hi_a = (np.array([f(x[:, :2], axis=0) for x in a]) for f in (np.min, np.max))
    lo_b, hi_b = (np.array([f(x[:, :2], axis=0) for x in b]) for f in (np.min, np.max))
    meet = np.all((lo_a[:, None] - margin <= hi_b[None]) & (lo_b[None] - margin <= hi_a[:, None]), axis=2)
    return [(int(i), int(j)) for i, j in zip(*np.nonzero(meet))]


def _road_of(group: list[_Piece], params: RoadParams) -> Road:
    rep = _representative(group)
    step = max(1, int(round(params.road_polyline_step_m / params.resample_m)))
    line = rep.line
    poly = np.vstack([line[:-1:step], line[-1:]]) if len(line) > 2 else line
    return Road(-1, rep.ends, rep.length, poly, len(group), tuple(sorted({p.agent for p in group})))


def match_roads(previous: Mapping[int, Road], roads: list[Road], params: RoadParams = RoadParams(),
                next_id: int | None = None) -> tuple[int, ...]:
    """An id for each of ``roads`` (their ``road_id`` is ignored): a through road keeps the id of the old road
    with the same ends; the others (and through roads without one) the id of the old road they overlap,
    ``_overlap`` within ``road_match_m``, optimal one to one; the rest new ids (in a canonical order)."""
    ids: list[int | None] = [None] * len(roads)
    by_ends = {r.ends: i for i, r in previous.items() if r.kind == THROUGH}
    for k, r in enumerate(roads):
        if r.kind == THROUGH and r.ends in by_ends:
            ids[k] = by_ends.pop(r.ends)
    taken = {i for i in ids if i is not None}
    old = [i for i in sorted(previous) if i not in taken]
    new = [k for k in range(len(roads)) if ids[k] is None]
    g = nx.Graph()
    for a, b in _box_pairs([previous[i].polyline for i in old], [roads[k].polyline for k in new], params.road_match_m):
        d = _overlap(previous[old[a]].polyline, roads[new[b]].polyline)
        if d <= params.road_match_m:
            g.add_edge(("old", old[a]), ("new", new[b]), cost=d)
    for comp in nx.connected_components(g):
        ia = sorted(i for side, i in comp if side == "old")
        kb = sorted(k for side, k in comp if side == "new")
        cost = np.full((len(ia), len(kb)), 1e9)
        for r, i in enumerate(ia):
            for c, k in enumerate(kb):
                if g.has_edge(("old", i), ("new", k)):
                    cost[r, c] = g.edges[("old", i), ("new", k)]["cost"]
        for r, c in zip(*linear_sum_assignment(cost)):
            if cost[r, c] <= params.road_match_m:
                ids[kb[c]] = ia[r]
    next_id = max([next_id or 1, *(i + 1 for i in previous)])
    canonical = sorted((k for k in range(len(roads)) if ids[k] is None), key=lambda k: (
        tuple(-1 if e is None else e for e in roads[k].ends), *np.round(roads[k].polyline[0, :2], 1),
        round(roads[k].length_m, 1)))
    for k in canonical:
        ids[k], next_id = next_id, next_id + 1
    return tuple(ids)


def build_road_graph(trajectories: Mapping[str, np.ndarray], params: RoadParams = RoadParams(),
                     previous: RoadGraph | None = None) -> RoadGraph:
    """Intersections and roads of all agents' trajectories (agent -> (N, 3) ordered world positions);
    with ``previous``, intersection and road ids are kept where the new ones match the old ones."""
    paths = {a: _with_end(resample_path(p, params.resample_m), p) for a, p in trajectories.items()}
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
    pieces, loops = [], 0
    for agent in sorted(paths):
        found, n = _pieces(agent, paths[agent], list(diff.ids), centres, params)
        pieces += found
        loops += n
    candidates = [_road_of(g, params) for g in _group(pieces, params)]
    before = previous.roads if previous else {}
    next_road_id = previous.diagnostics.get("next_road_id", 1) if previous else 1
    road_ids = match_roads(before, candidates, params, next_road_id)
    roads = {i: replace(r, road_id=i) for i, r in sorted(zip(road_ids, candidates), key=lambda t: t[0])}
    diagnostics = {"resampled_poses": {a: len(p) for a, p in paths.items()}, "turn_points": len(pts),
                   "noise_turn_points": int((labels == -1).sum()), "loops_dropped": loops,
                   "next_id": max([next_id, *(i + 1 for i in diff.ids), *(i + 1 for i in old)]),
                   "next_road_id": max([next_road_id, *(i + 1 for i in roads), *(i + 1 for i in before)])}
    return RoadGraph(intersections, roads, pts, tuple(owners), diff, tuple(sorted(set(roads) - set(before))),
                     tuple(sorted(set(before) - set(roads))), diagnostics)
