"""`urbansg query`: read-only SQL with a row limit and a statement timeout, on both backends."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from graph_store import open_store
from graph_store.readonly import run_readonly_query
from urbansg.core.results import format_result
from helpers import keyframe_record
from urbansg.core.errors import StoreError


@pytest.fixture
def filled_url(store_url):
    with open_store(store_url) as store:
        store.register_agent("a1")
        store.write_ingest([keyframe_record("a1", s, np.random.default_rng(s)) for s in range(12)])
    return store_url


def test_select_with_row_limit(filled_url):
    result = run_readonly_query(filled_url, "SELECT seq, n_points FROM keyframes ORDER BY seq", max_rows=5)
    assert result.columns == ("seq", "n_points")
    assert [r[0] for r in result.rows] == [0, 1, 2, 3, 4] and result.truncated


def test_writes_are_refused(filled_url):
    with pytest.raises(StoreError, match="query failed"):
        run_readonly_query(filled_url, "DELETE FROM keyframes")
    assert run_readonly_query(filled_url, "SELECT count(*) FROM keyframes").rows == ((12,),)


def test_statement_timeout(filled_url):
    slow = ("SELECT count(*) FROM range(3000000000) a" if filled_url.startswith("duckdb")
            else "SELECT pg_sleep(5)")
    with pytest.raises(StoreError, match="timeout|cancel"):
        run_readonly_query(filled_url, slow, timeout_s=0.3)


def test_formats(filled_url):
    result = run_readonly_query(filled_url, "SELECT agent_id, seq, scan_xyzi FROM keyframes ORDER BY seq LIMIT 2")
    table = format_result(result, "table")
    assert "agent_id" in table and "<1600 bytes>" in table and "(2 rows)" in table
    agent, seq, scan = format_result(result, "csv").splitlines()[1].split(",")
    assert (agent, seq) == ("a1", "0") and bytes.fromhex(scan) == bytes(result.rows[0][2])  # binary as hex, whole
    assert json.loads(format_result(result, "json"))["rows"][1]["seq"] == 1


def test_cli_query(filled_url):
    out = subprocess.run([sys.executable, "-m", "urbansg.cli", "query", "--db", filled_url, "--format", "csv",
                          "SELECT count(*) AS n FROM keyframes"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == ["n", "12"]
    bad = subprocess.run([sys.executable, "-m", "urbansg.cli", "query", "--db", filled_url, "SELECT * FROM nowhere"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "query failed" in bad.stderr and "Traceback" not in bad.stderr
