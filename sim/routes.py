"""Agents' routes: planned on the road graph (turning at junctions) or read from a TUM trajectory.

Vehicle frame: x forward, y left, z up, origin on the ground under the rear axle centre.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import networkx as nx
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from datasets.tum import Trajectory
from sim.geometry import Polyline, pose_2d
from sim.traffic import lane_offset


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
        return pose_2d(x, y, 0.0, float(self.lane.heading(s)))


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
    a node agent 0 has already passed, then follows it. Its maps can then only join once it reaches that route."""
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
        raise ValueError("no hub of the road graph admits meeting routes; use overlapping_routes")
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
            starts = [n for n, d in d_side.items() if d >= meet_after_m[0]
                      # agent 0 is there first, judged at full speed for both (a heuristic: both slow for
                      # corners; agent i arriving first would only drive ahead of agent 0 on the shared route)
                      and s_base[j] / speed < t_start + d / speed]
            if not starts:
                continue
            c = starts[int(rng.integers(len(starts)))]
            approach = nx.shortest_path(side, c, m, weight="length")
            path = approach + base[j + 1:]
            if len(set(path)) == len(path) and _arc_lengths(g, path)[-1] >= length:
                found = path
                used |= set(approach[:-1])
                break
        if found is None:
            return None
        routes.append(GraphRoute.from_nodes(g, found, drive_side, speed, t_start, corner_accel))
    return routes
