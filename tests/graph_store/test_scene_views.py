"""The SQL views users query (objects, intersections, roads, dynamic_tracks, object_observations, poses, events),
checked on both backends against what was written through the store."""
from __future__ import annotations

import numpy as np
import pytest

from urbansg.core.records import AgentTransformRecord, Box3, KeyframePoseRecord
from helpers import keyframe_record, observation_batch


def rows(store, sql: str) -> list:
    with store.read() as conn:
        return [tuple(r) for r in conn.exec_driver_sql(sql).all()]


@pytest.fixture
def city(store):
    """Two intersections, a road between them, two traffic lights (one fused from two observations), a parked car."""
    rng = np.random.default_rng(0)
    store.register_agent("a1")
    store.write_ingest([keyframe_record("a1", s, rng) for s in range(2)] +
                       [observation_batch("a1", 0), observation_batch("a1", 1)])
    T = np.eye(4)
    T[:3, 3] = (100.0, 50.0, 0.0)
    store.write_pose_revision("first", [AgentTransformRecord("a1", "m", np.eye(4))],
                              [KeyframePoseRecord("a1", 0, np.eye(4)), KeyframePoseRecord("a1", 1, np.eye(4))])
    store.write_pose_revision("loop", [AgentTransformRecord("a1", "m", T)], [KeyframePoseRecord("a1", 1, T)])
    with store.read() as conn:
        static_obs = [r.obs_id for r in conn.exec_driver_sql(
            "SELECT obs_id FROM observations WHERE kind = 'static' ORDER BY obs_id")]
    with store.graph_revision("observation", "test") as g:
        i1 = g.create_node("road", "intersection", position=(0, 0, 0), label="intersection")
        i2 = g.create_node("road", "intersection", position=(30, 40, 0), label="intersection")
        road = g.create_node("road", "road", position=(15, 20, 0), label="road")
        g.add_edge(road, i1, "road_from")
        g.add_edge(road, i2, "road_to")
        light = g.create_node("static", "traffic light", position=(10, 0, 3), label="traffic light",
                              box=Box3((10, 0, 3), (0.4, 0.4, 1.2)))
        g.set_members(light, static_obs)
        far = g.create_node("static", "traffic light", position=(500, 0, 3), label="traffic light")
        car = g.create_node("dynamic", "car", position=(12, 1, 0), label="car",
                            attributes={"parked": True, "agent_id": "a1"})
        g.add_edge(light, i1, "on")
    first = store.current_graph_revision()
    with store.graph_revision("pose_revision", "2") as g:
        g.split_node(light, [{"position": (10, 0, 3)}, {"position": (11, 0, 3)}])
        g.set_members(light, static_obs[:1])
    return {"i1": i1, "i2": i2, "road": road, "light": light, "far": far, "car": car, "first": first,
            "obs": static_obs}


def test_objects_and_spatial_filter(store, city):
    near = rows(store, "SELECT object_id FROM objects WHERE ST_Distance(geom, ST_Point(0, 0)) < 30 ORDER BY object_id")
    brute = sorted(n.node_id for n in store.nodes_as_of(layer="static") if np.hypot(*n.position[:2]) < 30)
    assert [r[0] for r in near] == brute and len(brute) == 2  # the light and its split part, not the far one
    assert rows(store, f"SELECT box_sx, label FROM objects WHERE object_id = {city['light']}") == [(0.4, "traffic light")]


def test_history_views_answer_as_of(store, city):
    r = city["first"]
    as_of = rows(store, f"SELECT object_id FROM objects_history WHERE valid_from <= {r} AND "
                        f"(valid_to IS NULL OR valid_to > {r}) ORDER BY object_id")
    assert [x[0] for x in as_of] == [n.node_id for n in store.nodes_as_of(r, layer="static")]
    assert len(as_of) == 2 and len(rows(store, "SELECT * FROM objects")) == 3


def test_roads_intersections_tracks(store, city):
    assert rows(store, "SELECT road_id, from_intersection, to_intersection, CAST(ST_Length(geom) AS INTEGER) FROM roads") == \
        [(city["road"], city["i1"], city["i2"], 50)]
    assert sorted(r[0] for r in rows(store, "SELECT intersection_id FROM intersections")) == [city["i1"], city["i2"]]
    assert rows(store, "SELECT track_id, parked, agent_id FROM dynamic_tracks") == [(city["car"], True, "a1")]


def test_object_observations_membership(store, city):
    now = rows(store, f"SELECT obs_id FROM object_observations WHERE object_id = {city['light']}")
    assert [r[0] for r in now] == city["obs"][:1] == sorted(store.node_members(city["light"]))
    assert store.node_members(city["light"], city["first"]) == set(city["obs"])


def test_poses_view_is_the_newest_revision_per_keyframe(store, city):
    got = rows(store, "SELECT agent_id, seq, x, y, revision FROM poses ORDER BY seq")
    latest = store.latest_pose_revision().revision
    assert got == [("a1", 0, 0.0, 0.0, latest - 1), ("a1", 1, 100.0, 50.0, latest)]


def test_events_view_lists_nodes(store, city):
    split = rows(store, "SELECT kind, cause_kind, nodes FROM events WHERE kind = 'split'")
    assert len(split) == 1 and split[0][1] == "pose_revision"
    assert f"{city['light']}:source" in split[0][2]


def test_read_only_queries_through_an_open_store(store, city):
    from urbansg.core.errors import StoreError

    def readonly_query(store, sql):
        return store.user_sql().run(sql, max_rows=100, timeout_s=10)

    assert readonly_query(store, "SELECT count(*) FROM objects").rows == ((3,),)
    for statement in ("DELETE FROM graph_nodes", "SELECT 1; DELETE FROM agents", "DROP VIEW objects"):
        with pytest.raises(StoreError):
            readonly_query(store, statement)
    assert readonly_query(store, "SELECT count(*) FROM agents").rows == ((1,),)


def test_roads_view_shows_dead_ends_and_free_roads_with_their_own_polylines(store, city):
    """Issue 14: a road with one intersection (dead end) or none (a drive past no intersection) is in ``roads``,
    with NULL ends; geom is the stored polyline (2D), whose length is checked against the vertices by hand."""
    dead_line = [[30.0, 40.0, 0.0], [30.0, 70.0, 0.0], [70.0, 70.0, 1.0]]  # 30 + 40 m; z is ignored
    free_line = [[200.0, 0.0, 0.0], [260.0, 0.0, 0.0]]
    with store.graph_revision("observation", "dead ends") as g:
        dead = g.create_node("road", "road", position=(30, 70, 0), label="road",
                             attributes={"road_id": 2, "kind": "dead_end", "ends": [9, None], "length_m": 70.0,
                                         "polyline": dead_line})
        g.add_edge(dead, city["i2"], "road_from")
        free = g.create_node("road", "road", position=(230, 0, 0), label="road",
                             attributes={"road_id": 3, "kind": "free", "ends": [None, None], "length_m": 60.0,
                                         "polyline": free_line})
    got = rows(store, "SELECT road_id, from_intersection, to_intersection, length_m, road_kind, "
                      "ST_Length(geom), ST_X(ST_StartPoint(geom)) FROM roads ORDER BY road_id")
    assert [r[:5] for r in got] == [(city["road"], city["i1"], city["i2"], None, None),
                                    (dead, city["i2"], None, 70.0, "dead_end"), (free, None, None, 60.0, "free")]
    assert [round(r[5], 6) for r in got] == [50.0, 70.0, 60.0] and got[1][6] == 30.0
    # spatial filters mix the polylines with points (same SRID on PostGIS)
    near = rows(store, "SELECT road_id FROM roads WHERE ST_Distance(geom, ST_Point(65, 75)) < 10")
    assert near == [(dead,)]
    with store.graph_revision("observation", "drop") as g:
        g.delete_node(city["i2"])  # its edges end: the dead end stays, with no intersection at all
    now = dict((r[0], r[1:]) for r in rows(store, "SELECT road_id, from_intersection, to_intersection FROM roads"))
    assert now[dead] == (None, None) and now[city["road"]] == (city["i1"], None)
    history = rows(store, f"SELECT version, from_intersection, valid_to FROM roads_history WHERE road_id = {dead}")
    assert history == [(1, city["i2"], None)]  # one version; its ends are those live when it began


def test_roads_views_are_readable_by_user_sql(store, city):
    result = store.user_sql().run("SELECT count(*) FROM roads_history", max_rows=10, timeout_s=10)
    assert result.rows == ((1,),)


def test_objects_view_shows_evidence(store):
    """Migration 0008: `confirmed` and `existence` columns from the fusion's attributes (NULL when absent)."""
    with store.graph_revision("observation", "evidence") as g:
        believed = g.create_node("static", "tree", position=(1, 2, 0), label="tree",
                                 attributes={"confirmed": True, "existence": 0.93})
        candidate = g.create_node("static", "tree", position=(9, 2, 0), label="tree",
                                  attributes={"confirmed": False, "existence": 0.4})
        old_style = g.create_node("static", "tree", position=(20, 2, 0), label="tree")
    got = {r[0]: (r[1], r[2]) for r in rows(store, "SELECT object_id, confirmed, existence FROM objects")}
    assert got[believed] == (True, pytest.approx(0.93)) and got[candidate] == (False, pytest.approx(0.4))
    assert got[old_style] == (None, None)
    assert [r[0] for r in rows(store, "SELECT object_id FROM objects WHERE confirmed")] == [believed]
    assert store.user_sql().run("SELECT count(*) FROM objects_history WHERE confirmed", max_rows=1,
                                timeout_s=10).rows == ((1,),)
