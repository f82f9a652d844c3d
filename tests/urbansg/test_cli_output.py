"""The command line never loses data and never drowns an error: exact CSV/JSON, geometry as WKT/GeoJSON, one JSON
document, Parquet, one line + exit 2 for every expected failure, read-only commands that create nothing."""
from __future__ import annotations

import csv
import io
import json
import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely
from hypothesis import given, settings, strategies as st
from typer.testing import CliRunner

from graph_store import open_store
from urbansg.core.records import AgentTransformRecord, KeyframePoseRecord
from helpers import keyframe_record
from urbansg.cli import app
from urbansg.core.results import Geometry, QueryResult, format_result

REPO = Path(__file__).resolve().parents[2]
finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(finite, finite), min_size=1, max_size=20))
def test_csv_and_json_floats_survive_a_round_trip_exactly(rows):
    result = QueryResult(("stamp", "x"), tuple(rows), False)
    parsed = list(csv.reader(io.StringIO(format_result(result, "csv"))))[1:]
    assert [(float(a), float(b)) for a, b in parsed] == rows
    document = json.loads(format_result(result, "json"))
    assert [(r["stamp"], r["x"]) for r in document["rows"]] == rows


@settings(max_examples=100, deadline=None)
@given(st.floats(min_value=1e8, max_value=4e9))
def test_the_table_rounds_but_never_a_timestamp(stamp):
    table = format_result(QueryResult(("stamp", "x"), ((stamp, 123456.789123456),), False), "table")
    cells = table.splitlines()[2].split()
    assert float(cells[0]) == stamp and cells[1] == "123456.789123"


def test_non_finite_and_binary_and_geometry_cells():
    point = Geometry(shapely.to_wkb(shapely.Point(1.25, -2.5)))
    result = QueryResult(("v", "b", "geom"), ((math.nan, b"\x00\xff", point), (math.inf, None, None)), False)
    rows = list(csv.reader(io.StringIO(format_result(result, "csv"))))
    assert rows[1] == ["NaN", "00ff", "POINT (1.25 -2.5)"] and rows[2] == ["Infinity", "", ""]
    document = json.loads(format_result(result, "json"))  # strict JSON: no bare NaN
    assert document["rows"][0] == {"v": "NaN", "b": "00ff", "geom": {"type": "Point", "coordinates": [1.25, -2.5]}}
    assert "<2 bytes>" in format_result(result, "table")


@pytest.fixture
def posed_url(store_url):
    """Keyframes whose stamps and positions need every digit, and a pose revision that places them."""
    rng = np.random.default_rng(3)
    records = [keyframe_record("a1", s, rng) for s in range(4)]
    records = [r.__class__(**{**r.__dict__, "stamp": 1797430000.123456789 + s * 0.1000001}) for s, r in enumerate(records)]
    poses = []
    for s in range(4):
        T = np.eye(4)
        T[:3, 3] = (123456.789012345 + s, -98765.4321098 - s, 1.0 / 3.0)
        poses.append(KeyframePoseRecord("a1", s, T))
    with open_store(store_url) as store:
        store.register_agent("a1")
        store.write_ingest(records)
        store.write_pose_revision("test", [AgentTransformRecord("a1", "map-a1", np.eye(4))], poses)
    return store_url, records, poses


def test_the_poses_view_as_csv_has_every_stamp_and_coordinate_exact(posed_url):
    url, records, poses = posed_url
    out = CliRunner().invoke(app, ["query", "--db", url, "--format", "csv",
                                   "SELECT seq, stamp, x, y, z, geom FROM poses ORDER BY seq"])
    assert out.exit_code == 0, out.output
    rows = list(csv.DictReader(io.StringIO(out.stdout)))
    assert [float(r["stamp"]) for r in rows] == [r.stamp for r in records]
    assert [(float(r["x"]), float(r["y"]), float(r["z"])) for r in rows] == [tuple(p.T_world_keyframe[:3, 3]) for p in poses]
    assert [shapely.from_wkt(r["geom"]).coords[0] for r in rows] == [tuple(p.T_world_keyframe[:2, 3]) for p in poses]


def test_json_is_one_document_with_geojson_and_parquet_keeps_types(posed_url, tmp_path):
    url, records, poses = posed_url
    out = CliRunner().invoke(app, ["query", "--db", url, "--format", "json", "SELECT seq, stamp, geom FROM poses ORDER BY seq"])
    document = json.loads(out.stdout)
    assert [r["stamp"] for r in document["rows"]] == [r.stamp for r in records]
    assert document["rows"][0]["geom"]["coordinates"] == list(poses[0].T_world_keyframe[:2, 3])
    path = tmp_path / "poses.parquet"
    done = CliRunner().invoke(app, ["query", "--db", url, "--format", "parquet", "--out", str(path),
                                    "SELECT seq, stamp, geom FROM poses ORDER BY seq"])
    assert done.exit_code == 0, done.output
    table = pq.read_table(path).to_pydict()
    assert table["stamp"] == [r.stamp for r in records]
    assert shapely.from_wkb(table["geom"][1]).coords[0] == tuple(poses[1].T_world_keyframe[:2, 3])
    refused = CliRunner().invoke(app, ["query", "--db", url, "--format", "parquet", "SELECT 1"])
    assert refused.exit_code == 2 and "--out" in refused.output


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(*args, env=None, cwd=None):
    return subprocess.run([sys.executable, "-m", "urbansg.cli", *args], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **(env or {})}, cwd=cwd or REPO)


def _one_line_exit_2(done) -> str:
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in done.stderr, done.stderr
    return lines[0]


def test_expected_failures_are_one_line_and_exit_2(tmp_path):
    port = _free_port()
    assert "URBANSG_INGEST__MAX_POINTS" in _one_line_exit_2(_cli("config", env={"URBANSG_INGEST__MAX_POINTS": "many"}))
    line = _one_line_exit_2(_cli("db", "current", "--db", f"postgresql+psycopg://postgres@127.0.0.1:{port}/test"))
    assert "cannot reach the database" in line and "--db" in line
    assert "no database at" in _one_line_exit_2(_cli("query", "--db", f"duckdb:///{tmp_path}/none.duckdb", "SELECT 1"))
    assert "UNAVAILABLE" in _one_line_exit_2(_cli("find", "--server", f"127.0.0.1:{port}", "--layer", "static"))
    assert "No such file" in _one_line_exit_2(_cli("eval", "--recording", str(tmp_path / "missing.pkl")))


def test_with_debug_the_traceback_is_shown(tmp_path):
    done = _cli("--debug", "query", "--db", f"duckdb:///{tmp_path}/none.duckdb", "SELECT 1")
    assert done.returncode != 0 and "Traceback" in done.stderr


def test_read_only_commands_create_nothing(tmp_path):
    url = "duckdb:///missing/dir/store.duckdb"  # relative: inside tmp_path
    for args in (["query", "--db", url, "SELECT 1"], ["find", "--db", url], ["history", "--db", url, "1"],
                 ["events", "--db", url], ["db", "current", "--db", url], ["render", "--db", url, "--out", "m.png"],
                 ["export", "trajectories", "--db", url, "--out", "traj"]):
        _one_line_exit_2(_cli(*args, cwd=tmp_path))
    assert list(tmp_path.iterdir()) == []


def test_the_command_line_starts_without_the_heavy_stack():
    code = "import sys, urbansg.cli\nprint(sorted(m for m in ('grpc', 'sqlalchemy', 'numpy', 'pydantic', 'duckdb') if m in sys.modules))"
    loaded = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert loaded.stdout.strip() == "[]"
    assert _cli("--version").stdout.startswith("urbansg ")


def test_choices_are_checked_before_anything_runs(tmp_path):
    assert CliRunner().invoke(app, ["query", "--format", "xml", "SELECT 1"]).exit_code == 2
    bad = CliRunner().invoke(app, ["demo", "--world", "osm:/nowhere.osm", "--out", str(tmp_path / "o")])
    assert bad.exit_code == 2 and "no OpenStreetMap file" in bad.output and not (tmp_path / "o").exists()
