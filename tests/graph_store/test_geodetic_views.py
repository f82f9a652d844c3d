"""Issue 17, item 2, on both backends: the store records one geodetic origin, and every view with x, y, z gives
lon, lat, alt and a WGS84 geometry computed by the database's own PROJ - checked against pyproj's geodesic
(Geod.fwd from the origin: the frame is azimuthal equidistant) - current and as of an earlier revision; without an
origin they are NULL."""
from __future__ import annotations

import math

import numpy as np
import pytest
import sqlalchemy as sa

from graph_store.geodetic import geodetic_origin, record_origin, require_origin
from graph_store.migrate import downgrade_engine, upgrade_engine
from urbansg.core.errors import NoGeodeticOriginError, OriginConflictError
from urbansg.core.geodetic import GeodeticOrigin
from urbansg.core.records import AgentTransformRecord, KeyframePoseRecord
from helpers import keyframe_record

pyproj = pytest.importorskip("pyproj", reason="pyproj is installed by make setup (the [export] extra)")
GEOD = pyproj.Geod(ellps="WGS84")
ORIGIN = GeodeticOrigin(51.7535, -1.2575, 30.0, 64.0)  # x axis 30 deg north of east
TOL_M = 1e-4  # two PROJ builds (the database's, pyproj's) agree far better than this


def rows(store, sql: str) -> list:
    with store.read() as conn:
        return [tuple(r) for r in conn.exec_driver_sql(sql).all()]


def _oracle(x: float, y: float) -> tuple[float, float]:
    yaw = math.radians(ORIGIN.yaw_deg)
    east, north = x * math.cos(yaw) - y * math.sin(yaw), x * math.sin(yaw) + y * math.cos(yaw)
    lon, lat, _ = GEOD.fwd(ORIGIN.lon, ORIGIN.lat, math.degrees(math.atan2(east, north)), math.hypot(east, north))
    return lon, lat


def _off_m(lon: float, lat: float, x: float, y: float) -> float:
    return GEOD.inv(lon, lat, *_oracle(x, y))[2]


@pytest.fixture
def world(store):
    """An intersection, a road with a polyline, a tree that moves in the second revision, a track, two poses."""
    rng = np.random.default_rng(0)
    store.register_agent("a1")
    store.write_ingest([keyframe_record("a1", s, rng) for s in range(2)])
    T = np.eye(4)
    T[:3, 3] = (300.0, -200.0, 1.5)
    store.write_pose_revision("first", [AgentTransformRecord("a1", "m", np.eye(4))],
                              [KeyframePoseRecord("a1", 0, np.eye(4)), KeyframePoseRecord("a1", 1, T)])
    with store.graph_revision("observation", "seed") as g:
        crossing = g.create_node("road", "intersection", position=(-400.0, 250.0, 0.0), label="intersection")
        road = g.create_node("road", "road", position=(-200.0, 125.0, 0.0), label="road",
                             attributes={"polyline": [[-400.0, 250.0, 0.0], [0.0, 0.0, 0.0], [800.0, 10.0, 0.0]],
                                         "length_m": 1271.7})
        g.add_edge(road, crossing, "road_from")
        tree = g.create_node("static", "tree", position=(1000.0, 500.0, 2.0), label="tree")
        car = g.create_node("dynamic", "car", position=(-50.0, -700.0, 0.0), label="car",
                            attributes={"parked": False, "agent_id": "a1"})
    first = store.current_graph_revision()
    with store.graph_revision("pose_revision", "2") as g:
        g.retransform_node(tree, position=(1010.0, 480.0, 2.5))
    return {"crossing": crossing, "road": road, "tree": tree, "car": car, "first": first}


def test_without_an_origin_the_geodetic_columns_are_null(store, world):
    assert geodetic_origin(store) is None
    for view in ("objects", "intersections", "dynamic_tracks", "roads", "poses", "graph_nodes_current"):
        assert set(rows(store, f"SELECT lon, lat, alt, geom_wgs84 IS NULL FROM {view}")) == {(None, None, None, True)}
    with pytest.raises(NoGeodeticOriginError, match="no geodetic origin.*--origin"):
        require_origin(store)


def test_views_give_lon_lat_on_the_geodesic_now_and_as_of(store, world):
    assert record_origin(store, ORIGIN, "test") is True
    assert geodetic_origin(store) == ORIGIN
    checked = 0
    for view in ("objects", "objects_history", "intersections", "dynamic_tracks_history", "roads", "poses",
                 "poses_history", "graph_node_history"):
        point = "lon, lat" if view == "roads" else "ST_X(geom_wgs84), ST_Y(geom_wgs84)"  # a road's geom: its line
        for x, y, z, lon, lat, alt, glon, glat in rows(store, f"SELECT x, y, z, lon, lat, alt, {point} FROM {view}"):
            assert _off_m(lon, lat, x, y) < TOL_M and (glon, glat) == (lon, lat)
            assert alt == pytest.approx(z + ORIGIN.altitude_m)
            checked += 1
    assert checked == 1 + 2 + 1 + 1 + 1 + 2 + 2 + 5  # the tree has two versions, so five in the node history
    r = world["first"]
    as_of = rows(store, f"SELECT x, y, lon, lat FROM objects_history WHERE valid_from <= {r} AND "
                        f"(valid_to IS NULL OR valid_to > {r})")
    assert [row[:2] for row in as_of] == [(1000.0, 500.0)] and _off_m(*as_of[0][2:], 1000.0, 500.0) < TOL_M


def test_a_roads_polyline_is_transformed_vertex_by_vertex(store, world):
    record_origin(store, ORIGIN, "test")
    wkt = "ST_AsText(geom_wgs84)"
    (text,), = rows(store, f"SELECT {wkt} FROM roads WHERE road_id = {world['road']}")
    vertices = [tuple(map(float, p.split())) for p in text[text.index("(") + 1:-1].split(",")]
    assert len(vertices) == 3
    for (lon, lat), (x, y) in zip(vertices, [(-400.0, 250.0), (0.0, 0.0), (800.0, 10.0)]):
        assert _off_m(lon, lat, x, y) < TOL_M
    assert vertices[1] == (ORIGIN.lon, ORIGIN.lat)


def test_the_same_origin_again_is_a_no_op_and_another_is_refused(store, world):
    assert record_origin(store, ORIGIN, "db upgrade") is True
    assert record_origin(store, GeodeticOrigin(ORIGIN.lat, ORIGIN.lon, 30.0, 64.0), "serve") is False
    for other in (GeodeticOrigin(ORIGIN.lat + 1e-5, ORIGIN.lon, 30.0, 64.0), GeodeticOrigin(ORIGIN.lat, ORIGIN.lon),
                  GeodeticOrigin(ORIGIN.lat, ORIGIN.lon, 30.0)):
        with pytest.raises(OriginConflictError) as refused:
            record_origin(store, other, "serve")
        assert refused.value.field == "origin" and "\n" not in str(refused.value)
    assert geodetic_origin(store) == ORIGIN and rows(store, "SELECT count(*) FROM geodetic_origin") == [(1,)]


def test_user_sql_reads_the_geodetic_columns(store, world):
    record_origin(store, ORIGIN, "test")
    result = store.user_sql().run("SELECT lon, lat FROM intersections", max_rows=10, timeout_s=10)
    (lon, lat), = result.rows
    assert _off_m(lon, lat, -400.0, 250.0) < TOL_M
    assert store.user_sql().run("SELECT lat FROM geodetic_origin", max_rows=1, timeout_s=10).rows == ((ORIGIN.lat,),)


def test_downgrade_to_0009_and_up_again_keeps_the_graph(store, world):
    record_origin(store, ORIGIN, "test")
    assert downgrade_engine(store.engine, "0009") == "0009"
    with store.engine.connect() as conn:
        assert "geodetic_origin" not in sa.inspect(conn).get_table_names()
        assert "lon" not in conn.exec_driver_sql("SELECT * FROM objects").keys()
    assert rows(store, "SELECT x, y FROM objects") == [(1010.0, 480.0)]
    assert upgrade_engine(store.engine) == "0010"
    assert rows(store, "SELECT lon FROM objects") == [(None,)]  # the origin went with its table
    elsewhere = GeodeticOrigin(-33.87, 151.21)
    assert record_origin(store, elsewhere, "test") is True  # a new origin, and the views follow it
    (lon, lat), = rows(store, "SELECT lon, lat FROM objects")
    azimuth, _, distance = GEOD.inv(elsewhere.lon, elsewhere.lat, lon, lat)
    assert distance == pytest.approx(math.hypot(1010.0, 480.0), abs=TOL_M)
    assert azimuth == pytest.approx(math.degrees(math.atan2(1010.0, 480.0)), abs=1e-6)
