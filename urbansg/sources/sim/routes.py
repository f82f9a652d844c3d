"""Agents' routes: planned on the road graph (turning at junctions) or read from a TUM trajectory.

Vehicle frame: x forward, y left, z up, origin on the ground under the rear axle centre.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import networkx as nx
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from urbansg.sources.tum import Trajectory
from urbansg.sources.sim.geometry import Polyline
from urbansg.sources.sim.traffic import lane_offset
from urbansg.core.errors import ValidationError
from urbansg.core.geometry import pose_from_xy_yaw


def _cost(a, b, d) -> float:
    # keep agents on streets rather than through car parks
    return d["length"] * (5.0 if d["road_class"] == "service" else 1.0)


def plan_route(graph: nx.Graph, waypoints: list) -> list:
    """Cheapest node path visiting the given nodes in order."""
    path = [waypoints[0]]
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        path += nx.shortest_path(graph, a, b, weight=_cost)[1:]
    return path


@dataclass(frozen=True)
class GraphRoute:
    """Drive along a node path in the driving-side lane from t_start: at ``speed`` on the straights, slower
    through corners so the lateral acceleration stays within ``max_lateral_accel`` (a car does not take a
    junction at 8 m/s: 90 degrees in 5 m at that speed is 13 m/s^2 and 150 degrees/s), braking and
    accelerating at up to ``max_longitudinal_accel``."""

    nodes: tuple
    lane: Polyline
    speed: float
    t_start: float
    max_lateral_accel: float = 3.0  # m/s^2 (comfortable urban driving)
    max_longitudinal_accel: float = 2.0  # m/s^2

    @classmethod
    def from_nodes(cls, graph: nx.Graph, nodes: list, drive_side: str, speed: float = 8.0, t_start: float = 0.0,
                   corner_accel: float = 3.0):
        centre = np.array([graph.nodes[n]["xy"] for n in nodes])
        width = float(np.median([graph.edges[a, b]["width"] for a, b in zip(nodes[:-1], nodes[1:])]))
        return cls(tuple(nodes), Polyline(centre).offset(lane_offset(width, drive_side)), speed, t_start, corner_accel)

    @cached_property
    def _timing(self) -> tuple[np.ndarray, np.ndarray]:
        """(arc length, time since t_start) samples of the speed profile."""
        ds = 0.25
        s = np.append(np.arange(0.0, self.lane.length, ds), self.lane.length)
        turn = np.abs(np.angle(np.exp(1j * np.diff(self.lane.heading(s)))))
        curvature = np.maximum(np.append(turn, 0.0), np.append(0.0, turn)) / ds  # heading change per metre
        v = np.minimum(self.speed, np.sqrt(self.max_lateral_accel / np.maximum(curvature, 1e-9)))
        step = np.diff(s)
        for i in range(1, len(v)):  # accelerate out of corners
            v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * self.max_longitudinal_accel * step[i - 1]))
        for i in range(len(v) - 2, -1, -1):  # brake before them
            v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * self.max_longitudinal_accel * step[i]))
        t = np.concatenate([[0.0], np.cumsum(step / (0.5 * (v[:-1] + v[1:])))])
        return s, t

    @property
    def duration(self) -> float:
        return float(self._timing[1][-1])

    def time_at(self, s: float) -> float:
        """Absolute time at which the vehicle is ``s`` metres along its lane."""
        arc, t = self._timing
        return self.t_start + float(np.interp(s, arc, t))

    def T_world_vehicle(self, t: float) -> np.ndarray:
        arc, times = self._timing
        s = float(np.interp(t - self.t_start, times, arc))  # waits at the start before t_start, stops at the end
        x, y = self.lane.at(s)
        return pose_from_xy_yaw(x, y, float(self.lane.heading(s)))


@dataclass(frozen=True)
class TrajectoryRoute:
    """Follow a given trajectory (TUM poses of the vehicle frame in the world) exactly, interpolated."""

    trajectory: Trajectory
    t_start: float = 0.0

    @property
    def duration(self) -> float:
        return float(self.trajectory.stamps[-1] - self.trajectory.stamps[0])

    def T_world_vehicle(self, t: float) -> np.ndarray:
        stamps = self.trajectory.stamps
        tq = float(np.clip(stamps[0] + (t - self.t_start), stamps[0], stamps[-1]))
        T = np.eye(4)
        T[:3, 3] = [np.interp(tq, stamps, self.trajectory.poses[:, i, 3]) for i in range(3)]
        slerp = Slerp(stamps, Rotation.from_matrix(self.trajectory.poses[:, :3, :3]))
        T[:3, :3] = slerp([tq]).as_matrix()[0]
        return T


def overlapping_routes(graph: nx.Graph, n_agents: int, rng: np.random.Generator, drive_side: str,
                       min_length: float = 300.0, speed: float = 8.0, stagger_s: float = 3.0,
                       corner_accel: float = 3.0) -> list[GraphRoute]:
    """Routes that all pass one hub node, from different starts to different ends, staggered in time."""
    giant = graph.subgraph(max(nx.connected_components(graph), key=len)).copy()
    nodes = list(giant.nodes)
    hub = nodes[int(rng.integers(len(nodes)))]
    dist = nx.single_source_dijkstra_path_length(giant, hub, weight=_cost)
    far = [n for n, d in dist.items() if d > min_length / 2] or nodes
    routes = []
    for i in range(n_agents):
        for _ in range(50):
            a, b = far[int(rng.integers(len(far)))], far[int(rng.integers(len(far)))]
            path = plan_route(giant, [a, hub, b])
            if len(set(path)) == len(path) and len(path) > 2:
                break
        routes.append(GraphRoute.from_nodes(giant, path, drive_side, speed, i * stagger_s, corner_accel))
    return routes


def _arc_lengths(graph: nx.Graph, path: list) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum([graph.edges[a, b]["length"] for a, b in zip(path[:-1], path[1:])])])


def meeting_routes(graph: nx.Graph, n_agents: int, rng: np.random.Generator, drive_side: str, length: float,
                   speed: float = 8.0, stagger_s: float = 3.0, hotspots: np.ndarray | None = None,
                   meet_after_m: tuple[float, float] = (50.0, 110.0), corner_accel: float = 3.0) -> list[GraphRoute]:
    """Routes that start apart and meet later (as separate sessions of one city do): agent 0 drives ``length``
    metres through a hub (the node with most ``hotspots`` - e.g. mapped objects - within 60 m); agent i > 0
    starts later, ``meet_after_m`` metres away on a side street no other agent uses, and joins agent 0's route at
    a node agent 0 has already passed (starting as much later as that needs), then follows it. Its maps can then
    only join once it reaches that route."""
    giant = graph.subgraph(max(nx.connected_components(graph), key=len)).copy()
    nodes = list(giant.nodes)
    xy = np.array([giant.nodes[n]["xy"] for n in nodes])
    if hotspots is not None and len(hotspots):
        d = np.linalg.norm(xy[:, None, :] - np.asarray(hotspots, float)[None, :, :2], axis=2)
        score = (d < 60.0).sum(axis=1) + rng.random(len(nodes)) * 0.5  # random tie-break
        order = [nodes[i] for i in np.argsort(-score)]
    else:
        order = [nodes[i] for i in rng.permutation(len(nodes))]
    # among the hubs with at least half the best hub's objects, the routes with the gentlest sharpest turn:
    # the agents' LiDAR odometry loses track in turns of 60+ degrees on these streets (measured on Oxford)
    best, n_tried = None, 0
    for hub in order[:60]:
        if hotspots is not None and len(hotspots) and score[nodes.index(hub)] < 0.5 * score.max():
            break
        routes = _meeting_routes_at(giant, hub, n_agents, rng, drive_side, length, speed, stagger_s, meet_after_m,
                                    corner_accel)
        if routes is None:
            continue
        sharpest = max(_sharpest_turn_deg(r, length, speed) for r in routes)
        if best is None or sharpest < best[0]:
            best = (sharpest, routes)
        n_tried += 1
        if n_tried >= 12:
            break
    if best is None:
        raise ValidationError("frames", f"no hub of this road graph admits meeting routes of {length:.0f} m; "
                                        "ask for fewer frames or routes=hub")
    return best[1]


def _sharpest_turn_deg(route: GraphRoute, length: float, speed: float, rate_hz: float = 10.0) -> float:
    """Largest heading change between consecutive frames over the first ``length`` metres."""
    s = np.arange(0.0, min(length, route.lane.length), speed / rate_hz)
    return float(np.degrees(np.abs(np.angle(np.exp(1j * np.diff(route.lane.heading(s))))).max(initial=0.0)))


def _meeting_routes_at(g: nx.Graph, hub, n_agents, rng, drive_side, length, speed, stagger_s, meet_after_m,
                       corner_accel):
    dist = nx.single_source_dijkstra_path_length(g, hub, weight=_cost)
    # agent 0: from about 0.3 * length before the hub to beyond it (a simple path of at least `length`)
    before = [n for n, d in dist.items() if 0.2 * length < d < 0.45 * length]
    after = [n for n, d in dist.items() if 0.8 * length < d < 1.6 * length]
    if not before or not after:
        return None
    base = None
    for _ in range(30):
        a, b = before[int(rng.integers(len(before)))], after[int(rng.integers(len(after)))]
        path = plan_route(g, [a, hub, b])
        if len(set(path)) == len(path) and _arc_lengths(g, path)[-1] >= length:
            base = path
            break
    if base is None:
        return None
    s_base = _arc_lengths(g, base)
    routes = [GraphRoute.from_nodes(g, base, drive_side, speed, 0.0, corner_accel)]
    used = set(base)
    for i in range(1, n_agents):
        t_start = i * stagger_s
        found = None
        # meeting nodes: junctions of the base route that agent 0 passes before agent i can get there
        for j in rng.permutation(len(base)):
            m = base[j]
            if g.degree(m) < 3 or not (0.15 * length <= s_base[j] <= 0.6 * length):
                continue
            side = g.subgraph([n for n in g.nodes if n not in used or n == m])
            d_side = nx.single_source_dijkstra_path_length(side, m, weight="length", cutoff=meet_after_m[1])
            starts = [n for n, d in d_side.items() if d >= meet_after_m[0]]
            if not starts:
                continue
            c = starts[int(rng.integers(len(starts)))]
            # agent 0 is there first, judged at full speed for both (a heuristic: both slow for corners; agent i
            # arriving first would only drive ahead of agent 0 on the shared route): on a long route the meeting
            # junction lies far along it, so agent i starts as much later as that needs
            t_meet = max(t_start, (s_base[j] - d_side[c]) / speed + stagger_s)
            approach = nx.shortest_path(side, c, m, weight="length")
            path = approach + base[j + 1:]
            if len(set(path)) == len(path) and _arc_lengths(g, path)[-1] >= length:
                found, t_start = path, t_meet
                used |= set(approach[:-1])
                break
        if found is None:
            return None
        routes.append(GraphRoute.from_nodes(g, found, drive_side, speed, t_start, corner_accel))
    return routes


# -- the showcase (the default demo): starts apart, a shared street, a loop, an opposite-direction meeting ----
@dataclass(frozen=True)
class ShowcasePlan:
    """What ``showcase_routes`` built, for the ground truth and the docs: node paths and where agents meet."""

    ring: tuple  # agent 0's block ring (closed: first node repeated at the end)
    shared: tuple  # nodes agent 1 drives behind agent 0, same direction
    opposite: tuple  # nodes agent 2 drives against agent 0's direction (its only contact with the others)


def _path_length(g: nx.Graph, path: list) -> float:
    return float(sum(g.edges[a, b]["length"] for a, b in zip(path[:-1], path[1:])))


def _turn_deg(g: nx.Graph, a, b, c) -> float:
    u = np.asarray(g.nodes[b]["xy"]) - g.nodes[a]["xy"]
    v = np.asarray(g.nodes[c]["xy"]) - g.nodes[b]["xy"]
    return float(np.degrees(abs(np.angle(complex(*v) / complex(*u)))))


def _extend(g: nx.Graph, path: list, forbidden: set, min_length: float, rng: np.random.Generator,
            max_turn_deg: float = 100.0, tries: int = 200) -> list | None:
    """``path`` continued from its last node by a random walk on nodes not in ``forbidden`` (nor already on
    the path), never turning more than ``max_turn_deg`` at a node, until it is ``min_length`` long."""
    for _ in range(tries):
        p, length = list(path), _path_length(g, path)
        while length < min_length:
            options = [n for n in g.neighbors(p[-1]) if n not in forbidden and n not in p
                       and (len(p) < 2 or _turn_deg(g, p[-2], p[-1], n) <= max_turn_deg)]
            if not options:
                break
            n = options[int(rng.integers(len(options)))]
            length += g.edges[p[-1], n]["length"]
            p.append(n)
        if length >= min_length:
            return p
    return None


def _block_rings(g: nx.Graph, min_len: float, max_len: float) -> list[list]:
    rings = []
    for cycle in nx.minimum_cycle_basis(g, weight="length"):
        sub = g.subgraph(cycle)
        if len(cycle) < 4 or any(sub.degree(n) != 2 for n in cycle):
            continue
        order = [cycle[0]]
        while len(order) < len(cycle):
            order.append(next(n for n in sub.neighbors(order[-1]) if n not in order[-2:]))
        if min_len <= _path_length(g, order + order[:1]) <= max_len:
            rings.append(order)
    return rings


def showcase_routes(graph: nx.Graph, n_agents: int, rng: np.random.Generator, drive_side: str, duration_s: float,
                    speed: float = 8.0, corner_accel: float = 3.0, ring_m: tuple[float, float] = (300.0, 560.0),
                    min_start_gap_m: float = 40.0, min_distance_m: float = 400.0, tries: int = 400) -> tuple[list[GraphRoute], ShowcasePlan]:
    """The default demo's three routes on a street grid, each at least ``duration_s`` long:

    - agent 0 drives once round a block ring and on along its first streets again: it comes back to where it
      started after a whole ring of odometry (an intra-agent loop), then leaves the ring;
    - agent 1 starts elsewhere on a side street, turns onto agent 0's ring behind it early on and follows it
      for two streets in the same direction (the maps can join early), then leaves on streets of its own;
    - agent 2 starts elsewhere again, on streets nobody else drives, and meets the others only once: along
      two streets of agent 0's ring driven the opposite way, after agent 0 has passed there; then it leaves
      on streets of its own again. No street or junction of agent 2's is on the others' routes otherwise.
    Each drives at least ``min_distance_m`` in ``duration_s``. Headings at the start are whatever the streets
    give (different for the three). Agents are not told
    about each other; the start times follow from the meeting order (agent 1 reaches the ring some seconds
    behind agent 0). Raises ValueError when the graph admits no such plan."""
    g = graph.subgraph(max(nx.connected_components(graph), key=len)).copy()
    need = speed * duration_s + 40.0  # at full speed the whole time: long enough whatever the corners cost
    rings = _block_rings(g, *ring_m)
    if not rings:
        raise ValueError("no block ring of the wanted size")
    for _ in range(tries):
        ring = rings[int(rng.integers(len(rings)))]
        k = len(ring)
        r0 = int(rng.integers(k))
        ring = ring[r0:] + ring[:r0]
        if rng.random() < 0.5:
            ring = [ring[0]] + ring[1:][::-1]
        # agent 0: the ring, then again along its first two streets, then away
        base = ring + ring[:1] + ring[1:3]
        a_path = _extend(g, base, set(ring), need, rng) if _path_length(g, base) < need else base
        if a_path is None or len(a_path) - len(base) < 1:
            continue
        used_a = set(a_path)
        # agent 1: a side street into ring[1], behind agent 0 along ring[1] -> ring[3], then away
        approach = _extend(g, [ring[1]], used_a, 50.0, rng, tries=20)
        if approach is None or _path_length(g, approach) > 130.0:
            continue
        b_base = approach[::-1] + ring[2:4]
        b_path = _extend(g, b_base, used_a - {ring[3]}, need, rng)
        if b_path is None:
            continue
        used_ab = used_a | set(b_path)
        paths = [a_path, b_path]
        starts = np.array([g.nodes[p[0]]["xy"] for p in paths])
        if np.linalg.norm(starts[0] - starts[1]) < min_start_gap_m:
            continue
        routes = [GraphRoute.from_nodes(g, p, drive_side, speed, 0.0, corner_accel) for p in paths]
        # agent 1 reaches ring[1] 4 s after agent 0
        t_a1 = routes[0].time_at(_arc_lengths(g, a_path)[1])
        t_b1 = routes[1].time_at(_arc_lengths(g, b_path)[len(approach) - 1])
        t0 = [0.0, t_a1 + 4.0 - t_b1]
        stretch = None
        if n_agents > 2:
            # agent 2: two streets of agent 0's way out of the ring or of agent 1's own streets, driven the other
            # way after their owner has passed there; its other streets and junctions touch nobody's route
            windows = []
            for owner, path, first in ((0, a_path, len(base)), (1, b_path, len(b_base))):
                arc = _arc_lengths(g, path)
                driven = float(np.interp(duration_s, routes[owner]._timing[1], routes[owner]._timing[0]))
                for n in (3, 2):  # two streets, or one
                    windows += [(owner, path[j:j + n], arc[j + n - 1]) for j in range(first, len(path) - n + 1)
                                if arc[j + n - 1] <= driven - 10.0 and arc[j + n - 1] - arc[j] >= 60.0]
            found = None
            for w in sorted(rng.permutation(len(windows)), key=lambda w: -len(windows[w][1])):  # longest first
                owner, window, arc_end = windows[int(w)]
                stretch_c = window[::-1]
                c_in = _extend(g, [stretch_c[0]], used_ab, 120.0, rng, tries=20)
                if c_in is None or _path_length(g, c_in) > 320.0:
                    continue
                c_base = c_in[::-1] + stretch_c[1:]
                c_path = _extend(g, c_base, used_ab - {stretch_c[-1]}, need, rng, tries=50)
                if c_path is None or (set(c_path) - set(stretch_c)) & used_ab:
                    continue
                start_c = np.asarray(g.nodes[c_path[0]]["xy"])
                if min(np.linalg.norm(starts - start_c, axis=1)) < min_start_gap_m:
                    continue
                found = (owner, c_path, len(c_in), arc_end, stretch_c)
                break
            if found is None:
                continue
            owner, c_path, n_in, arc_end, stretch = found
            route_c = GraphRoute.from_nodes(g, c_path, drive_side, speed, 0.0, corner_accel)
            t_owner_left = routes[owner].time_at(arc_end) + t0[owner]
            t_c_in = route_c.time_at(_arc_lengths(g, c_path)[n_in - 1])
            t0.append(max(t_owner_left + 10.0 - t_c_in, 6.0))
            routes.append(route_c)
        routes = routes[:n_agents]
        t0 = t0[:n_agents]
        shift = -min(t0)
        routes = [GraphRoute(r.nodes, r.lane, r.speed, t + shift, r.max_lateral_accel) for r, t in zip(routes, t0)]
        if any(r.duration < duration_s or float(np.interp(duration_s, *r._timing[::-1])) < min_distance_m
               for r in routes):
            continue
        return routes, ShowcasePlan(tuple(ring + ring[:1]), tuple(ring[1:4]), tuple(stretch or ()))
    raise ValueError("the road graph admits no showcase plan (block ring, shared street, opposite meeting)")
