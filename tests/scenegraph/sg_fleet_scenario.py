"""A small fleet for the builder, fed as ingest and SLAM would: three agents on a street grid, parked and moving cars
(tracker ids reused far away), lights and trees, drifting poses corrected by later revisions, one map joined late.

``feed(store, step)`` writes the input round by round and calls ``step()`` after every write, so a builder sees the
same interleaving of observations and pose revisions on every run; ``dump(store)`` is everything the builder wrote
(node versions, edges, events, members) in a comparable form.
"""
from __future__ import annotations

import math

import numpy as np

from sg_store_data import batch, dynamic, ingest, keyframes, polyline_poses, pose, publish, static

ROUTES = {  # world corners of each agent's drive (a 3 x 3 grid of 80 m blocks)
    "a1": [(0, 0), (160, 0), (160, 160), (80, 160)],
    "a2": [(0, 80), (160, 80), (160, 0), (240, 0)],
    "a3": [(80, -40), (80, 160), (0, 160), (0, 80)],
}
JOINED_LATE = "a3"  # in a map of its own, 500 m off, until the last rounds
CHUNK = 8  # keyframes per agent and round
PARKED = [(40 + 37 * k % 200, 4.0 + 8 * (k % 2), 0.0) for k in range(12)]
TREES = [(20.0 * k, -6.0, 0.0) for k in range(1, 12)] + [(86.0, 20.0 * k, 0.0) for k in range(8)]
LIGHTS = [(x + 4.0, y + 4.0, 3.0) for x in (0, 80, 160) for y in (0, 80, 160)]


def _drift(k: int, agent: str) -> np.ndarray:
    """Odometry error after k keyframes: a slow yaw and a lateral creep, different per agent."""
    sign = {"a1": 1, "a2": -1, "a3": 1}[agent]
    return pose(0.02 * k, sign * 0.015 * k, sign * 0.0008 * k)


def _local(T: np.ndarray, world) -> tuple:
    inv = np.linalg.inv(T)
    return tuple(inv[:3, :3] @ np.asarray(world, dtype=float) + inv[:3, 3])


def _observations(agent: str, k: int, T: np.ndarray, instance_base: int) -> tuple[list, list]:
    """What keyframe k of ``agent`` (true pose T) sees: objects within 25 m, in its own frame."""
    here = T[:2, 3]
    near = [p for p in (*TREES, *LIGHTS, *PARKED) if math.dist(p[:2], here) < 25]
    statics = [static("traffic light" if p in LIGHTS else "tree", _local(T, p)) for p in near if p not in PARKED]
    dyn = [dynamic(instance_base + i, _local(T, (p[0] + 0.15 * (k % 3), p[1], p[2])), 1.7e9 + k)
           for i, p in enumerate(PARKED) if p in near]
    ahead = T[:3, :3] @ np.array([12.0 + 0.5 * (k % 10), 0.0, 0.0]) + T[:3, 3]  # a car driving ahead
    dyn.append(dynamic(instance_base + 50 + k // 10, _local(T, ahead), 1.7e9 + k + 0.05, label="van"))
    if k % 17 == 5:  # a tracker id reused for another car far away: a jump, a second segment
        dyn.append(dynamic(instance_base + 50 + k // 10, _local(T, ahead + np.array([45.0, 0, 0])), 1.7e9 + k + 0.1))
    return statics, dyn


def _published(agent: str, k: int, T: np.ndarray, corrected: bool, joined: bool) -> np.ndarray:
    P = T if corrected else T @ _drift(k, agent)
    return P if agent != JOINED_LATE or joined else pose(500, 0) @ P


def feed(store, step) -> None:
    truth = {a: polyline_poses(c, step=4.0) for a, c in ROUTES.items()}
    bases = {"a1": 100, "a2": 200, "a3": 300}
    phase = {"a1": 0, "a2": 1, "a3": 2}
    for a in ROUTES:
        store.register_agent(a)
    rounds = max(math.ceil(len(t) / CHUNK) for t in truth.values())
    corrected: dict[str, int] = {a: 0 for a in ROUTES}  # keyframes below this have their true pose
    joined = False
    for r in range(rounds):
        for a, poses in truth.items():
            seqs = range(r * CHUNK, min(len(poses), (r + 1) * CHUNK))
            if not seqs:
                continue
            items = keyframes(a, seqs)
            for k in seqs:
                statics, dyn = _observations(a, k, poses[k], bases[a])
                items.append(batch(a, k, statics, dyn))
            ingest(store, items)
            step()
            if (r + phase[a]) % 4 != 3:  # now and then a chunk's poses come a round late: observations wait
                done = seqs.stop
                published = {(a, k): _published(a, k, poses[k], k < corrected[a], joined)
                             for k in range(max(0, done - 2 * CHUNK), min(done, len(poses)))}
                maps = {a: "map" if a != JOINED_LATE or joined else "m3"}
                publish(store, published, "odometry", maps)
                step()
        if r % 3 == 2:  # a loop closure corrects an agent's drift so far
            a = list(ROUTES)[(r // 3) % 3]
            corrected[a] = min(len(truth[a]), (r + 1) * CHUNK)
            fixed = {(a, k): _published(a, k, truth[a][k], True, joined) for k in range(corrected[a])}
            publish(store, fixed, "loop_closure", {a: "map" if a != JOINED_LATE or joined else "m3"})
            step()
        if r == rounds - 2:  # the late agent's map joins the others
            joined = True
            moved = {(JOINED_LATE, k): _published(JOINED_LATE, k, T, k < corrected[JOINED_LATE], True)
                     for k, T in enumerate(truth[JOINED_LATE][:(r + 1) * CHUNK])}
            publish(store, moved, "map_join", {a: "map" for a in ROUTES})
            step()


def dump(store) -> dict:
    """Every node version, edge, event (without its wall-clock time) and member set the builder wrote."""
    revisions = [g.revision for g in store.graph_revisions()]
    versions, edges = {}, {}
    for r in revisions:
        for n in store.nodes_as_of(r):
            versions[(n.node_id, n.version)] = n
        for e in store.edges_as_of(r):
            edges[e.edge_id] = e
    events = [(e.event_id, e.revision, e.kind, e.cause_kind, e.cause_ref, e.nodes, e.details) for e in store.events()]
    members = {(n.node_id, r): frozenset(store.node_members(n.node_id, r))
               for r in revisions for n in store.nodes_as_of(r) if n.valid_from == r}
    return {"revisions": [(g.revision, g.cause_kind, g.cause_ref) for g in store.graph_revisions()],
            "versions": versions, "edges": edges, "events": events, "members": members}
