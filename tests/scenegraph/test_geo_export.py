"""Issue 17, item 2: `urbansg export geojson|geoparquet` on both backends, read back with GeoPandas: the CRS is
EPSG:4326, the features and their attributes are the store's (now and as of an earlier revision), and a point's
lon/lat is where the geodesic from the origin says (pyproj.Geod; the frame is azimuthal equidistant). A store
without an origin is one line and exit code 2."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from graph_store import open_store
from urbansg.core.records import Box3

gpd = pytest.importorskip("geopandas", reason="GeoPandas is installed by make setup (the [export] extra)")
import pyarrow.parquet as pq  # noqa: E402
from pyproj import Geod  # noqa: E402

GEOD = Geod(ellps="WGS84")
LAT, LON, YAW = 51.752, -1.2577, -15.0
TOL_M = 1e-3  # GeoJSON keeps 9 decimals of a degree (0.1 mm); the views' PROJ and the geodesic agree far closer


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "urbansg.cli", *args], capture_output=True, text=True, timeout=120)


def _oracle(x: float, y: float) -> tuple[float, float]:
    yaw = math.radians(YAW)
    east, north = x * math.cos(yaw) - y * math.sin(yaw), x * math.sin(yaw) + y * math.cos(yaw)
    lon, lat, _ = GEOD.fwd(LON, LAT, math.degrees(math.atan2(east, north)), math.hypot(east, north))
    return lon, lat


def _off_m(lon: float, lat: float, x: float, y: float) -> float:
    return GEOD.inv(lon, lat, *_oracle(x, y))[2]


@pytest.fixture
def city(empty_store_url):
    """An origin, then two revisions: intersections, a road with a polyline, objects, a track; then a tree moves
    and the sign is deleted."""
    done = _cli("db", "upgrade", "--db", empty_store_url, "--origin", f"{LAT},{LON},{YAW}")
    assert done.returncode == 0 and "geodetic origin" in done.stdout, done.stderr
    with open_store(empty_store_url) as store:
        with store.graph_revision("observation", "seed") as g:
            a = g.create_node("road", "intersection", position=(0, 0, 0), label="intersection")
            b = g.create_node("road", "intersection", position=(300, 40, 0), label="intersection")
            road = g.create_node("road", "road", position=(150, 20, 0), label="road",
                                 attributes={"polyline": [[0, 0, 0], [150, 0, 0], [300, 40, 0]], "length_m": 305.2,
                                             "kind": "through"})
            g.add_edge(road, a, "road_from")
            g.add_edge(road, b, "road_to")
            tree = g.create_node("static", "tree", position=(120.0, 8.0, 0.5), label="tree",
                                 box=Box3((120.0, 8.0, 2.0), (1.5, 1.5, 4.0)), attributes={"confirmed": True})
            sign = g.create_node("static", "traffic sign", position=(-650.0, 900.0, 1.0), label="traffic sign")
            car = g.create_node("dynamic", "car", position=(30, 2, 0), label="car",
                                attributes={"parked": True, "agent_id": "car1"})
        first = store.current_graph_revision()
        with store.graph_revision("pose_revision", "2") as g:
            g.retransform_node(tree, position=(121.0, 7.0, 0.5))
            g.delete_node(sign)
        last = store.current_graph_revision()
    return {"url": empty_store_url, "first": first, "last": last, "tree": tree, "sign": sign, "car": car,
            "road": road, "crossings": (a, b)}


def _read(city, fmt: str, layer: str, path, *extra: str):
    done = _cli("export", fmt, "--db", city["url"], "--layer", layer, "--out", str(path), *extra)
    assert done.returncode == 0, done.stderr
    frame = gpd.read_file(path) if fmt == "geojson" else gpd.read_parquet(path)
    assert frame.crs is not None and frame.crs.to_epsg() == 4326
    assert f"{len(frame)} features" in done.stdout
    return frame


@pytest.mark.parametrize("fmt", ["geojson", "geoparquet"])
def test_objects_read_back_with_geopandas(city, tmp_path, fmt):
    with open_store(city["url"], read_only=True) as store:
        want = {n.node_id: n for n in store.nodes_as_of(layer="static")}
    frame = _read(city, fmt, "objects", tmp_path / f"objects.{fmt}")
    assert sorted(frame["object_id"]) == sorted(want) == [city["tree"]]
    row = frame.iloc[0]
    node = want[int(row["object_id"])]
    assert (row["label"], row["x"], row["y"], row["z"]) == (node.label, *node.position)
    assert bool(row["confirmed"]) is True and row["box_sx"] == 1.5
    assert _off_m(row.geometry.x, row.geometry.y, *node.position[:2]) < TOL_M
    assert _off_m(row["lon"], row["lat"], *node.position[:2]) < 1e-6  # the attribute keeps every digit


@pytest.mark.parametrize("fmt", ["geojson", "geoparquet"])
def test_every_layer_as_of_an_earlier_revision(city, tmp_path, fmt):
    extra = ("--as-of", str(city["first"]))
    objects = _read(city, fmt, "objects", tmp_path / f"o.{fmt}", *extra)
    assert sorted(objects["object_id"]) == sorted([city["tree"], city["sign"]])
    tree = objects[objects["object_id"] == city["tree"]].iloc[0]
    assert (tree["x"], tree["y"]) == (120.0, 8.0) and _off_m(tree.geometry.x, tree.geometry.y, 120.0, 8.0) < TOL_M
    sign = objects[objects["object_id"] == city["sign"]].iloc[0]  # 1.1 km out: still on the geodesic
    assert _off_m(sign.geometry.x, sign.geometry.y, -650.0, 900.0) < TOL_M
    crossings = _read(city, fmt, "intersections", tmp_path / f"i.{fmt}", *extra)
    assert sorted(crossings["intersection_id"]) == sorted(city["crossings"])
    origin = crossings[crossings["x"] == 0].iloc[0].geometry
    assert (origin.x, origin.y) == pytest.approx((LON, LAT), abs=1e-9)
    tracks = _read(city, fmt, "tracks", tmp_path / f"t.{fmt}", *extra)
    assert list(tracks["track_id"]) == [city["car"]] and list(tracks["agent_id"]) == ["car1"]
    assert bool(tracks.iloc[0]["parked"]) is True
    roads = _read(city, fmt, "roads", tmp_path / f"r.{fmt}", *extra)
    assert list(roads["road_id"]) == [city["road"]] and roads.iloc[0].geometry.geom_type == "LineString"
    assert (int(roads.iloc[0]["from_intersection"]), int(roads.iloc[0]["to_intersection"])) == city["crossings"]
    vertices = list(roads.iloc[0].geometry.coords)
    assert len(vertices) == 3
    assert max(_off_m(lon, lat, x, y) for (lon, lat), (x, y) in zip(vertices, [(0, 0), (150, 0), (300, 40)])) < TOL_M


def test_geojson_is_rfc_7946_and_geoparquet_carries_its_crs(city, tmp_path):
    _read(city, "geojson", "objects", tmp_path / "o.geojson")
    document = json.loads((tmp_path / "o.geojson").read_text())
    assert "crs" not in document  # RFC 7946: always WGS84 lon/lat, no crs member
    lon, lat = document["features"][0]["geometry"]["coordinates"]
    assert abs(lon - LON) < 0.01 and abs(lat - LAT) < 0.01  # longitude first
    _read(city, "geoparquet", "roads", tmp_path / "r.parquet")
    geo = json.loads(pq.read_schema(tmp_path / "r.parquet").metadata[b"geo"])
    column = geo["columns"][geo["primary_column"]]
    assert column["encoding"] == "WKB" and column["crs"]["id"] == {"authority": "EPSG", "code": 4326}


def test_a_store_without_an_origin_says_so_in_one_line(duckdb_url, tmp_path):
    assert _cli("db", "upgrade", "--db", duckdb_url).returncode == 0
    out = tmp_path / "objects.geojson"
    done = _cli("export", "geojson", "--db", duckdb_url, "--layer", "objects", "--out", str(out))
    assert done.returncode == 2 and not out.exists()
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "no geodetic origin" in lines[0] and "--origin LAT,LON" in lines[0], done.stderr


def test_bad_layer_and_a_second_origin_are_one_line(city, tmp_path):
    done = _cli("export", "geoparquet", "--db", city["url"], "--layer", "buildings", "--out", str(tmp_path / "b"))
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        "error: --layer: one of objects, intersections, tracks, roads, got 'buildings'"]
    again = _cli("db", "upgrade", "--db", city["url"], "--origin", f"{LAT},{LON},{YAW}")
    assert again.returncode == 0 and "already recorded" in again.stdout
    other = _cli("db", "upgrade", "--db", city["url"], "--origin", f"{LAT},{LON}")
    lines = other.stderr.strip().splitlines()
    assert other.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: --origin: the store's world")


def test_serve_refuses_a_bad_origin_before_it_starts(duckdb_url):
    done = _cli("serve", "--db", duckdb_url, "--insecure", "--listen", "127.0.0.1:1", "--origin", "51.7,-1.2,east")
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        "error: --origin: expected numbers as LAT,LON[,YAW_DEG[,ALT_M]], got '51.7,-1.2,east'"]
