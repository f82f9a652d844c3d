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
    (road,) = rows(store, "SELECT from_intersection, to_intersection, ST_Length(geom) FROM roads")
    assert set(road[:2]) == {j[0] for j in junctions} and abs(road[2] - 100) < 8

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
    assert all(abs(m[1] - j[1] - 3) < 1e-6 for m, j in zip(moved, junctions))
    assert report.events.get("retransform", 0) >= 2 + 1 + 4  # two intersections, the light, four tracks
    retransforms = [e for e in store.events() if e.kind == "retransform" and e.revision in report.revisions]
    assert {e.cause_kind for e in retransforms} == {"pose_revision"} and first < int(retransforms[0].cause_ref)
    after = rows(store, track_sql)
    assert np.allclose([a[5] for a in after], [t[5] + 3 for t in tracks])
    assert SceneGraphBuilder(store).step().revisions == ()
