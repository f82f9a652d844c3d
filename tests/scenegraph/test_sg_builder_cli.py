"""`urbansg scenegraph --once` brings a DuckDB store up to date and a second run changes nothing."""
from __future__ import annotations

from typer.testing import CliRunner

from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from sg_store_data import batch, ingest, keyframes, pose, publish, static
from urbansg.cli import app


def test_scenegraph_once(duckdb_url):
    upgrade_to_head(duckdb_url)
    with open_store(duckdb_url) as store:
        store.register_agent("a1")
        ingest(store, keyframes("a1", [0]) + [batch("a1", 0, [static("tree", (4, 0, 2), (2, 2, 4))])])
        publish(store, {("a1", 0): pose()})
    first = CliRunner().invoke(app, ["scenegraph", "--db", duckdb_url, "--once"])
    assert first.exit_code == 0, first.output
    assert "'create': 1" in first.output
    second = CliRunner().invoke(app, ["scenegraph", "--db", duckdb_url, "--once"])
    assert second.exit_code == 0 and "revisions []" in second.output
    with open_store(duckdb_url) as store:
        assert [n.kind for n in store.nodes_as_of(layer="static")] == ["tree"]
