"""Roads, intersections and dynamic tracks written by the builder, read back through the SQL views."""
from __future__ import annotations

import math

import numpy as np

from scenegraph.builder import SceneGraphBuilder
from sg_store_data import batch, dynamic, ingest, keyframes, pose, publish, static, polyline_poses

CORNERS = [(0, 0), (100, 0), (100, 100), (200, 100)]  # a stair: two right-angle turns, one street between


def rows(store, sql: str) -> list:
    with store.read() as conn:
        return [tuple(r) for r in conn.exec_driver_sql(sql).all()]


def to_keyframe(T: np.ndarray, world) -> tuple:
    return tuple(np.linalg.inv(T)[:3, :3] @ np.asarray(world, float) + np.linalg.inv(T)[:3, 3])


def test_roads_intersections_and_tracks_in_the_views(store):
    store.register_agent("a1")
    poses = polyline_poses(CORNERS)
    n = len(poses)
    items = keyframes("a1", range(n))
    for k in range(10):  # tracks seen from keyframes 0-9: a parked car, a moving car, a reused tracker id
        T = poses[k]
        cars = [dynamic(1, to_keyframe(T, (10 + 0.2 * (k % 2), 4, 0)), k), dynamic(2, to_keyframe(T, (3 * k, -4, 0)), k),
                dynamic(3, to_keyframe(T, (5 if k < 5 else 60, 8, 0)), k, label="van")]
        items.append(batch("a1", k, dynamics=cars))
    corner = next(k for k, T in enumerate(poses) if np.allclose(T[:2, 3], (100, 0)))
    items.append(batch("a1", corner, [static("traffic light", (3, 4, 3))]))
    ingest(store, items)
    first = publish(store, {("a1", k): T for k, T in enumerate(poses)})
    builder = SceneGraphBuilder(store)
    builder.step()

    junctions = rows(store, "SELECT intersection_id, x, y FROM intersections ORDER BY x + y")
    assert len(junctions) == 2
    for (_, x, y), (cx, cy) in zip(junctions, CORNERS[1:3]):
        assert math.hypot(x - cx, y - cy) < 5
    # the street between the corners, and (issue 14) the first and last legs as dead ends of 100 m each
    (road,) = rows(store, "SELECT from_intersection, to_intersection, ST_Length(geom) FROM roads "
                          "WHERE to_intersection IS NOT NULL")
    assert set(road[:2]) == {j[0] for j in junctions} and abs(road[2] - 100) < 8
    dead = rows(store, "SELECT from_intersection, ST_Length(geom), length_m FROM roads WHERE to_intersection IS NULL "
                       "ORDER BY x + y")
    assert [d[0] for d in dead] == [j[0] for j in junctions]
    assert all(abs(d[1] - 100) < 8 and abs(d[2] - 100) < 8 for d in dead)
    kinds = sorted(e.kind for e in store.edges_as_of() if e.kind in ("road_from", "road_to"))
    assert kinds == ["road_from"] * 3 + ["road_to"]  # both ends of the through road, one of each dead end
    road_ids = rows(store, "SELECT road_id FROM roads ORDER BY road_id")

    track_sql = ("SELECT CAST(attributes->>'instance' AS INTEGER) AS i, CAST(attributes->>'segment' AS INTEGER) AS s, "
                 "parked, agent_id, label, x FROM dynamic_tracks ORDER BY i, s")
    tracks = rows(store, track_sql)
    assert [t[:5] for t in tracks] == [(1, 0, True, "a1", "car"), (2, 0, False, "a1", "car"),
                                      (3, 0, True, "a1", "car"), (3, 1, True, "a1", "car")]  # a van is a car
    assert np.allclose([t[5] for t in tracks], [10.1, 27.0, 5.0, 60.0])  # parked: the median; moving: where last seen
    # the light at the first corner lies on that intersection
    (light,) = [n.node_id for n in store.nodes_as_of(layer="static")]
    on = [(e.source, e.target) for e in store.edges_as_of() if e.kind == "on"]
    assert (light, junctions[0][0]) in on

    shift = pose(3, 0)  # the whole map moves 3 m: same intersection ids, moved; tracks follow
    publish(store, {("a1", k): shift @ T for k, T in enumerate(poses)})
    report = builder.step()
    moved = rows(store, "SELECT intersection_id, x, y FROM intersections ORDER BY x + y")
    assert [m[0] for m in moved] == [j[0] for j in junctions]
    assert rows(store, "SELECT road_id FROM roads ORDER BY road_id") == road_ids  # roads moved, not replaced
    assert all(abs(m[1] - j[1] - 3) < 1e-6 for m, j in zip(moved, junctions))
    assert report.events.get("retransform", 0) >= 2 + 3 + 1 + 4  # two intersections, three roads, the light, 4 tracks
    retransforms = [e for e in store.events() if e.kind == "retransform" and e.revision in report.revisions]
    assert {e.cause_kind for e in retransforms} == {"pose_revision"} and first < int(retransforms[0].cause_ref)
    after = rows(store, track_sql)
    assert np.allclose([a[5] for a in after], [t[5] + 3 for t in tracks])
    assert SceneGraphBuilder(store).step().revisions == ()


def test_dead_end_and_free_roads_are_nodes_with_edges_and_survive_a_pose_revision(store):
    """Issue 14: an L-turn (one intersection, both legs end freely) and a straight drive (no intersection) give
    three roads in the view; a parked car on a leg links to that dead-end road; a noisy pose revision moves the
    roads without creating or deleting any; a restarted builder has nothing to do."""
    store.register_agent("a1")
    store.register_agent("a2")
    l_poses, straight = polyline_poses([(0, 0), (100, 0), (100, 100)]), polyline_poses([(0, 500), (120, 500)])
    items = keyframes("a1", range(len(l_poses))) + keyframes("a2", range(len(straight)))
    items += [batch("a1", k, dynamics=[dynamic(1, to_keyframe(l_poses[k], (40, 4, 0)), k)]) for k in range(10)]
    ingest(store, items)
    publish(store, {**{("a1", k): T for k, T in enumerate(l_poses)}, **{("a2", k): T for k, T in enumerate(straight)}})
    builder = SceneGraphBuilder(store)
    builder.step()

    ((junction, jx, jy),) = rows(store, "SELECT intersection_id, x, y FROM intersections")
    assert math.hypot(jx - 100, jy) < 5
    roads = rows(store, "SELECT road_id, from_intersection, to_intersection, road_kind, length_m, ST_Length(geom) "
                        "FROM roads ORDER BY y, x")
    assert [r[1:4] for r in roads] == [(junction, None, "dead_end"), (junction, None, "dead_end"),
                                       (None, None, "free")]
    for (*_, length, geom_length), expected in zip(roads, (math.hypot(jx, jy), math.hypot(jx - 100, jy - 100), 120)):
        assert abs(length - expected) < 2.5 and abs(geom_length - length) < 1.0
    edges = [(e.source, e.target, e.kind) for e in store.edges_as_of() if e.kind in ("road_from", "road_to")]
    assert sorted(edges) == sorted((r[0], junction, "road_from") for r in roads[:2])  # one edge per dead end
    (car,) = [n.node_id for n in store.nodes_as_of(layer="dynamic")]
    assert [(e.source, e.target) for e in store.edges_as_of() if e.kind == "on"] == [(car, roads[0][0])]

    rng = np.random.default_rng(2)
    noisy = {("a1", k): pose(*(T[:2, 3] + rng.normal(0, 0.2, 2)), math.atan2(T[1, 0], T[0, 0]))
             for k, T in enumerate(l_poses)}
    publish(store, noisy)
    report = builder.step()
    assert report.events.get("create", 0) == 0 and report.events.get("delete", 0) == 0, report.events
    assert report.events.get("retransform", 0) >= 3  # the intersection and its two roads moved
    assert [r[0] for r in rows(store, "SELECT road_id FROM roads ORDER BY y, x")] == [r[0] for r in roads]
    assert SceneGraphBuilder(store).step().revisions == ()


def test_a_graph_written_before_road_ids_is_continued_in_place(store):
    """Road nodes from before issue 14 (no road_id, no dead ends): a restarted builder keeps the through road's node,
    gives it an id, and adds the dead ends at the next recomputation."""
    store.register_agent("a1")
    poses = polyline_poses(CORNERS)
    ingest(store, keyframes("a1", range(len(poses))))
    publish(store, {("a1", k): T for k, T in enumerate(poses)})
    SceneGraphBuilder(store).step()
    ((through, ),) = rows(store, "SELECT road_id FROM roads WHERE to_intersection IS NOT NULL")
    dead = [r[0] for r in rows(store, "SELECT road_id FROM roads WHERE to_intersection IS NULL")]
    (node,) = [n for n in store.nodes_as_of(layer="road") if n.node_id == through]
    legacy = {k: v for k, v in node.attributes.items() if k not in ("road_id", "kind")}
    with store.graph_revision("observation", "as written by schema 6") as g:
        g.update_node(through, attributes=legacy)
        for d in dead:
            g.delete_node(d)
    publish(store, {("a1", k): pose(1, 0) @ T for k, T in enumerate(poses)})
    report = SceneGraphBuilder(store).step()
    assert report.events.get("create", 0) == 2 and report.events.get("delete", 0) == 0, report.events
    now = rows(store, "SELECT road_id, road_kind, CAST(attributes->>'road_id' AS INTEGER) FROM roads ORDER BY x + y")
    assert [r[:2] for r in now] == [(now[0][0], "dead_end"), (through, "through"), (now[2][0], "dead_end")]
    assert len({r[2] for r in now}) == 3
    assert SceneGraphBuilder(store).step().revisions == ()


def test_select_from_roads_is_not_empty_after_a_50_m_drive(store):
    store.register_agent("a1")
    store.register_agent("a2")
    straight, turn = polyline_poses([(0, 0), (50, 0)]), polyline_poses([(0, 300), (25, 300), (25, 325)])
    ingest(store, keyframes("a1", range(len(straight))))
    publish(store, {("a1", k): T for k, T in enumerate(straight)})
    SceneGraphBuilder(store).step()
    assert rows(store, "SELECT road_kind, from_intersection, to_intersection, round(length_m) FROM roads") == \
        [("free", None, None, 50.0)]
    ingest(store, keyframes("a2", range(len(turn))))
    publish(store, {("a2", k): T for k, T in enumerate(turn)})
    SceneGraphBuilder(store).step()
    assert len(rows(store, "SELECT * FROM roads")) >= 2  # the 25 + 25 m L-turn adds at least one road
