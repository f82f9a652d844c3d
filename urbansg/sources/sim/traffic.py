"""Moving cars, cyclists and pedestrians that follow streets and sidewalks as closed loops over time."""
from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np

from urbansg.core import classes as C
from urbansg.sources.sim.geometry import Polyline

ACTOR_KINDS = {
    # kind: (semantic class, size (l, w, h), speed range m/s)
    "car": (C.MOVING_CAR, (4.4, 1.8, 1.5), (6.0, 12.0)),
    "cyclist": (C.MOVING_BICYCLIST, (1.8, 0.6, 1.75), (3.0, 6.0)),
    "pedestrian": (C.MOVING_PERSON, (0.6, 0.6, 1.75), (1.0, 1.7)),
}


@dataclass(frozen=True)
class Actor:
    id: int
    kind: str
    semantic: int
    size: tuple[float, float, float]
    path: Polyline  # closed loop: there on one side, back on the other (no teleports)
    speed: float
    s0: float

    def state(self, t) -> tuple[np.ndarray, np.ndarray]:
        """(xy, yaw) at time(s) t."""
        s = np.mod(self.s0 + self.speed * np.asarray(t, dtype=np.float64), self.path.length)
        window = 0.5 if self.kind == "pedestrian" else 2.0
        return self.path.at(s), self.path.heading(s, window)


def lane_offset(width: float, drive_side: str) -> float:
    """Signed lateral offset of a lane centre from the street centreline (+ = left)."""
    return (width / 4.0) * (1.0 if drive_side == "left" else -1.0)


def random_walk(graph: nx.Graph, rng: np.random.Generator, min_length: float, start=None) -> list:
    """Nodes of a random walk that does not turn back, preferring non-service streets."""
    nodes = list(graph.nodes)
    node = start if start is not None else nodes[int(rng.integers(len(nodes)))]
    walk, prev, length = [node], None, 0.0
    while length < min_length:
        nbrs = [n for n in graph.neighbors(node) if n != prev]
        if not nbrs:
            break
        w = np.array([0.2 if graph.edges[node, n]["road_class"] == "service" else 1.0 for n in nbrs])
        nxt = nbrs[int(rng.choice(len(nbrs), p=w / w.sum()))]
        length += graph.edges[node, nxt]["length"]
        walk.append(nxt)
        prev, node = node, nxt
    return walk


def loop_path(centre: np.ndarray, offset: float, same_side: bool) -> Polyline:
    """Out along the street at ``offset`` and back: other side for vehicles, same side for walkers."""
    out = Polyline(centre).offset(offset).xy
    back = Polyline(centre[::-1]).offset(offset).xy if not same_side else out[::-1]
    return Polyline(np.vstack([out, back]))


def spawn_traffic(graph: nx.Graph, drive_side: str, rng: np.random.Generator, counts: dict[str, int],
                  first_id: int, walk_length: float = 400.0) -> tuple[Actor, ...]:
    giant = graph.subgraph(max(nx.connected_components(graph), key=len))
    actors, next_id = [], first_id
    for kind in ("car", "cyclist", "pedestrian"):
        semantic, size, (vmin, vmax) = ACTOR_KINDS[kind]
        for _ in range(counts.get(kind, 0)):
            walk = random_walk(giant, rng, walk_length)
            if len(walk) < 2:
                continue
            centre = np.array([giant.nodes[n]["xy"] for n in walk])
            width = float(np.median([giant.edges[a, b]["width"] for a, b in zip(walk[:-1], walk[1:])]))
            side = 1.0 if drive_side == "left" else -1.0
            if kind == "car":
                path = loop_path(centre, lane_offset(width, drive_side), same_side=False)
            elif kind == "cyclist":
                path = loop_path(centre, side * max(width / 2 - 0.8, 0.5), same_side=False)
            else:
                path = loop_path(centre, float(rng.choice([-1.0, 1.0])) * (width / 2 + 1.8), same_side=True)
            if path.length < 5.0:
                continue
            actors.append(Actor(next_id, kind, semantic, size, path, float(rng.uniform(vmin, vmax)),
                                float(rng.uniform(0, path.length))))
            next_id += 1
    return tuple(actors)
