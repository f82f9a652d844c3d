"""A random versioned scene graph written through the store's revision writer, and brute-force oracles over
ALL its node versions (numpy), for the query API tests."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from urbansg.core.records import Box3

LABELS = ("traffic light", "tree", "car", "pole", "traffic sign", "building", "bicycle", "pedestrian")


@dataclass
class City:
    versions: dict  # column -> np.ndarray over all versions (node_id, version, valid_from, valid_to, x, y, label, layer)
    roads: dict  # road node id -> (from intersection id, to intersection id)
    revisions: list[int]
    intersections: list[int]
    snapshots: dict  # revision -> {node_id: (version, x, y, label)} read as CURRENT right after it committed
    created_at: dict  # revision -> created_at

    def live(self, revision: int | None) -> np.ndarray:
        v = self.versions
        if revision is None:
            return v["valid_to"] == 0
        return (v["valid_from"] <= revision) & ((v["valid_to"] == 0) | (v["valid_to"] > revision))


def build_city(store, seed: int = 0, n_static: int = 120, n_revisions: int = 4) -> City:
    rng = np.random.default_rng(seed)
    revisions, intersections, roads = [], [], {}
    with store.graph_revision("observation", "city") as g:
        corners = [(0.0, 0.0), (100.0, 0.0), (100.0, 80.0), (0.0, 80.0)]
        intersections = [g.create_node("road", "intersection", position=(x, y, 0), label="intersection")
                         for x, y in corners]
        for a, b in zip(intersections, intersections[1:] + intersections[:1]):
            road = g.create_node("road", "road", position=(0, 0, 0), label="road")
            g.add_edge(road, a, "road_from")
            g.add_edge(road, b, "road_to")
            roads[road] = (a, b)
        nodes = []
        for _ in range(n_static):
            x, y = rng.uniform(-20, 120), rng.uniform(-20, 100)
            label = LABELS[rng.integers(len(LABELS))]
            box = Box3((x, y, 1.0), (0.5, 0.5, 2.0)) if rng.random() < 0.5 else None
            layer = "dynamic" if label in ("car", "pedestrian", "bicycle") and rng.random() < 0.5 else "static"
            nodes.append(g.create_node(layer, label, position=(x, y, 1.0), label=label, box=box,
                                       attributes={"n": int(rng.integers(100))}))
    revisions.append(g.revision)
    snapshots = {g.revision: _snapshot(store)}
    alive = set(nodes)
    for _ in range(n_revisions):
        with store.graph_revision("pose_revision", "move") as g:
            for node in rng.choice(sorted(alive), size=25, replace=False):
                g.retransform_node(int(node), position=tuple(rng.uniform(-20, 120, 3)))
            for node in rng.choice(sorted(alive), size=3, replace=False):
                if rng.random() < 0.5:
                    g.update_node(int(node), label=LABELS[rng.integers(len(LABELS))])
            gone = [int(n) for n in rng.choice(sorted(alive), size=3, replace=False)]
            g.merge_nodes(gone[0], gone[1:])
            alive -= set(gone[1:])
            moved = intersections[int(rng.integers(4))]
            g.retransform_node(moved, position=(*rng.uniform(-5, 105, 2), 0.0))
        revisions.append(g.revision)
        snapshots[g.revision] = _snapshot(store)
    created = {r.revision: r.created_at for r in store.graph_revisions()}
    return City(read_versions(store), roads, revisions, intersections, snapshots, created)


def _snapshot(store) -> dict:
    """The replay oracle: what 'current' looked like right after a revision (no as-of logic involved)."""
    return {n.node_id: (n.version, n.position[0], n.position[1], n.label) for n in store.nodes_as_of(None)}


def read_versions(store) -> dict:
    with store.read() as conn:
        rows = conn.exec_driver_sql(
            "SELECT v.node_id, v.version, v.valid_from, coalesce(v.valid_to, 0), v.x, v.y, v.label, n.layer "
            "FROM graph_node_versions v JOIN graph_nodes n ON n.node_id = v.node_id").all()
    cols = list(zip(*rows))
    names = ("node_id", "version", "valid_from", "valid_to", "x", "y", "label", "layer")
    return {n: np.array(c, dtype=object if n in ("label", "layer") else float if n in ("x", "y") else np.int64)
            for n, c in zip(names, cols)}


def segment_distance(px, py, a, b) -> np.ndarray:
    """Brute force: sample the segment densely and take the smallest distance (independent of the SQL formula)."""
    t = np.linspace(0.0, 1.0, 20001)
    sx, sy = a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])
    return np.array([np.min(np.hypot(sx - x, sy - y)) for x, y in zip(px, py)])
