"""Agents' routes: planned on the road graph (turning at junctions) or read from a TUM trajectory.

Vehicle frame: x forward, y left, z up, origin on the ground under the rear axle centre.
"""
from __future__ import annotations

from dataclasses import dataclass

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
    """Drive along a node path in the driving-side lane at constant speed, from t_start."""

    nodes: tuple
    lane: Polyline
    speed: float
    t_start: float

    @classmethod
    def from_nodes(cls, graph: nx.Graph, nodes: list, drive_side: str, speed: float = 8.0, t_start: float = 0.0):
        centre = np.array([graph.nodes[n]["xy"] for n in nodes])
        width = float(np.median([graph.edges[a, b]["width"] for a, b in zip(nodes[:-1], nodes[1:])]))
        return cls(tuple(nodes), Polyline(centre).offset(lane_offset(width, drive_side)), speed, t_start)

    @property
    def duration(self) -> float:
        return self.lane.length / self.speed

    def T_world_vehicle(self, t: float) -> np.ndarray:
        s = self.speed * (t - self.t_start)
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
                       min_length: float = 300.0, speed: float = 8.0, stagger_s: float = 3.0) -> list[GraphRoute]:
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
        routes.append(GraphRoute.from_nodes(giant, path, drive_side, speed, t_start=i * stagger_s))
    return routes
