"""Stores for the picture tests, written through the public writer APIs.

``tiny_graph``: a hand-made graph (two revisions: creates, then a merge and a split) with two agents' poses
and loop closures, for exact counts. ``simulated_city``: a procedural city observed by several agents, first
in unjoined maps, then joined (a SLAM batch with intra- and inter-agent loop closures), the scene-graph
builder run after each: realistic roads, objects, tracks and merges.
"""
from __future__ import annotations

import hashlib
import math
from itertools import count

import numpy as np

from graph_store import slam_tables
from urbansg.core.records import (
    AgentTransformRecord, Box3, DynamicObservationRecord, KeyframePoseRecord, KeyframeRecord, LoopEdge,
    ObservationBatchRecord, StaticObservationRecord,
)

_batch_ids = count()
SIM_CLASS = {"tree": "tree", "traffic_sign": "traffic sign", "traffic_light": "traffic light"}


def yaw_pose(x: float, y: float, yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = (x, y)
    return T


def keyframe(agent: str, seq: int) -> KeyframeRecord:
    scan = np.zeros((4, 4), dtype="<f4").tobytes()
    return KeyframeRecord(agent, seq, 1.7e9 + seq, np.eye(4), 4, scan, None,
                          hashlib.sha256(f"{agent}/{seq}".encode()).hexdigest())


def batch(agent: str, seq: int, statics=(), dynamics=()) -> ObservationBatchRecord:
    n = next(_batch_ids)
    return ObservationBatchRecord(agent, seq, n, tuple(statics), tuple(dynamics),
                                  hashlib.sha256(f"{agent}/{seq}/{n}".encode()).hexdigest())


def publish(store, poses: dict, cause: str = "test", loops=(), maps: dict | None = None) -> int:
    """A pose revision (a delta) with its loop closures, as the SLAM worker commits it; every agent is in its own
    map unless ``maps`` (agent -> map id) says otherwise (a join)."""
    agents = sorted({a for a, _ in poses})
    return slam_tables.commit_slam_batch(
        store, cause, [AgentTransformRecord(a, (maps or {}).get(a, f"map-{a}"), np.eye(4)) for a in agents],
        [KeyframePoseRecord(a, s, T) for (a, s), T in sorted(poses.items())], {}, [], list(loops))


def loop(edge_id: int, target: tuple, source: tuple, kind: str = "scancontext") -> LoopEdge:
    return LoopEdge(0, target[0], target[1], source[0], source[1], np.eye(4), kind,
                    0.1, 0.2, 0.9, target[0] != source[0], edge_id)


def ingest(store, items) -> None:
    outcomes = store.write_ingest(list(items))
    assert all(o.status.value == "stored" for o in outcomes), outcomes


def tiny_graph(store) -> dict:
    """r1: 2 intersections, a road, 3 traffic lights, a tree, a parked and a moving car, agent a's map-layer
    keyframe nodes, a node of a layer of its own; two agents' poses (pose revision p1) with an intra-agent loop.
    r2 (pose revision p2: agent b moved 5 m, an inter-agent loop): lights A and B merge into A, the moving car
    is deleted. r3 (same pose revision): the tree splits in two."""
    for agent in ("a", "b"):
        store.register_agent(agent)
        ingest(store, [keyframe(agent, s) for s in range(6)])
    poses_a = {("a", s): yaw_pose(10.0 * s, 0.0) for s in range(6)}
    poses_b = {("b", s): yaw_pose(10.0 * s, 30.0) for s in range(6)}
    p1 = publish(store, {**poses_a, **poses_b}, "first", [loop(0, ("a", 0), ("a", 5), "proximity")])
    with store.graph_revision("pose_revision", str(p1), p1) as g:
        i1 = g.create_node("road", "intersection", position=(0, 0, 0), label="intersection")
        i2 = g.create_node("road", "intersection", position=(50, 0, 0), label="intersection")
        road = g.create_node("road", "road", position=(25, 0, 0), label="road",
                             attributes={"polyline": [[0, 0, 0], [25, 1, 0], [50, 0, 0]], "length_m": 50.0})
        g.add_edge(road, i1, "road_from")
        g.add_edge(road, i2, "road_to")
        box = Box3((10, 5, 3), (0.4, 0.4, 1.2))
        light_a = g.create_node("static", "traffic light", position=(10, 5, 3), label="traffic light", box=box)
        light_b = g.create_node("static", "traffic light", position=(10.5, 5, 3), label="traffic light", box=box)
        light_c = g.create_node("static", "traffic light", position=(40, -5, 3), label="traffic light")
        tree = g.create_node("static", "tree", position=(20, 10, 2), label="tree",
                             box=Box3((20, 10, 2), (3, 3, 6), (math.cos(0.2), 0, 0, math.sin(0.2))))
        parked = g.create_node("dynamic", "car", position=(30, 4, 0), label="car",
                               attributes={"parked": True, "agent_id": "a"})
        moving = g.create_node("dynamic", "car", position=(35, -3, 0), label="car",
                               attributes={"parked": False, "agent_id": "b"})
        g.add_edge(light_a, i1, "on")
        keyframes = [g.create_node("map", "keyframe", position=(10.0 * s, 0, 0), label="keyframe",
                                   attributes={"agent_id": "a", "seq": s}) for s in range(6)]
        for k0, k1 in zip(keyframes[:-1], keyframes[1:]):
            g.add_edge(k0, k1, "odometry")
        other = g.create_node("landmark", "bench", position=(45, 8, 0), label="bench")
    r1 = store.current_graph_revision()
    p2 = publish(store, {k: yaw_pose(T[0, 3] + 5.0, T[1, 3]) for k, T in poses_b.items()}, "join",
                 [loop(1, ("a", 2), ("b", 2))])
    with store.graph_revision("pose_revision", str(p2), p2) as g:
        g.merge_nodes(light_a, [light_b], position=(10.25, 5, 3))
        g.delete_node(moving)
    r2 = store.current_graph_revision()
    with store.graph_revision("observation", "more views of the tree", p2) as g:
        tree_parts = g.split_node(tree, [{"position": (20, 10, 2)}, {"position": (23, 10, 2)}])
    r3 = store.current_graph_revision()
    return {"r1": r1, "r2": r2, "r3": r3, "p1": p1, "p2": p2, "lights": (light_a, light_b, light_c), "tree": tree,
            "tree_parts": tuple(tree_parts),
            "parked": parked, "moving": moving, "intersections": (i1, i2), "road": road, "keyframes": tuple(keyframes),
            "other": other,
            "poses": {**poses_a, **poses_b}}


def simulated_city(store, blocks=(4, 4), block_size: float = 90.0, n_agents: int = 3, spacing_m: float = 6.0,
                   route_m: float = 400.0, seed: int = 3) -> dict:
    """A procedural city driven by ``n_agents``; two pose revisions (unjoined, joined) and the builder after each."""
    from scenegraph.builder import SceneGraphBuilder
    from urbansg.sources.sim.procedural import procedural_layout
    from urbansg.sources.sim.routes import overlapping_routes
    from urbansg.sources.sim.world import WorldParams, build_world

    world = build_world(procedural_layout(seed, blocks=blocks, block_size=block_size), seed=seed,
                        params=WorldParams(street_tree_probability=0.25))
    rng = np.random.default_rng(seed)
    routes = overlapping_routes(world.graph, n_agents, rng, world.layout.drive_side, min_length=route_m)
    statics = [o for o in world.objects if o.kind in SIM_CLASS]
    parked = [o for o in world.objects if o.kind == "parked_car"]
    movers = [a for a in world.actors if a.kind == "car"]
    true, unjoined, items = {}, {}, []
    for k, route in enumerate(routes):
        agent = f"agent{k}"
        store.register_agent(agent)
        offset = yaw_pose(150.0 * k, -120.0 * k, 0.15 * k)  # each agent's own map before the join
        for seq, s in enumerate(np.arange(0.0, route.lane.length, spacing_m)):
            t = route.time_at(s)
            T = route.T_world_vehicle(t)
            true[(agent, seq)], unjoined[(agent, seq)] = T, offset @ T
            items.append(keyframe(agent, seq))
            items.append(batch(agent, seq, _statics_seen(T, statics, rng), _dynamics_seen(T, t, parked, movers)))
    ingest(store, items)
    p1 = publish(store, unjoined, "unjoined")
    builder = SceneGraphBuilder(store)
    builder.step()
    r1 = store.current_graph_revision()
    loops = _loop_closures(true)
    p2 = publish(store, true, "map_join", loops, maps={a: "map-agent0" for a, _ in true})
    builder.step()
    return {"r1": r1, "r2": store.current_graph_revision(), "p1": p1, "p2": p2, "true": true,
            "unjoined": unjoined, "loops": loops, "world": world}


def _to_keyframe(T: np.ndarray, xyz) -> np.ndarray:
    inv = np.linalg.inv(T)
    return inv[:3, :3] @ np.asarray(xyz, dtype=float) + inv[:3, 3]


def _statics_seen(T, objects, rng, range_m: float = 30.0) -> list[StaticObservationRecord]:
    out = []
    heading = math.atan2(T[1, 0], T[0, 0])
    for o in objects:
        if math.dist(o.center[:2], T[:2, 3]) > range_m or rng.random() < 0.3:
            continue
        centre = _to_keyframe(T, o.center) + rng.normal(0, 0.1 * min(o.size[0], o.size[1]), 3)
        yaw = o.yaw - heading
        box = Box3(tuple(float(v) for v in centre), tuple(float(v) for v in o.size),
                   (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))
        out.append(StaticObservationRecord(SIM_CLASS[o.kind], 0.9, box.center, box, 0, None, "cam0"))
    return out


def _dynamics_seen(T, t, parked, movers, range_m: float = 25.0) -> list[DynamicObservationRecord]:
    out = []
    for o in parked:
        if math.dist(o.center[:2], T[:2, 3]) <= range_m:
            out.append(DynamicObservationRecord(o.id, "cam0", "car", 0.9, tuple(_to_keyframe(T, o.center)), None, t))
    for a in movers:
        xy, _ = a.state(t)
        if math.dist(xy, T[:2, 3]) <= range_m:
            out.append(DynamicObservationRecord(a.id, "cam0", "car", 0.9, tuple(_to_keyframe(T, (*xy, 0.8))), None, t))
    return out


def _loop_closures(true: dict, radius_m: float = 4.0, min_gap: int = 15) -> list:
    """Loop edges between keyframes that are near in the world: other agents, or the same agent much later."""
    keys = sorted(true)
    xy = np.array([true[k][:2, 3] for k in keys])
    loops, used = [], {}
    for i, a in enumerate(keys):
        d = np.hypot(*(xy - xy[i]).T)
        for j in np.nonzero(d < radius_m)[0]:
            b = keys[j]
            same = a[0] == b[0]
            earlier = used.setdefault((a[0], b[0]), [])
            if j <= i or (same and abs(a[1] - b[1]) < min_gap) or any(abs(a[1] - s) < min_gap for s in earlier):
                continue
            earlier.append(a[1])  # closures spaced along the route keep the picture readable
            loops.append(loop(len(loops), a, b, "proximity" if same else "scancontext"))
    return loops
