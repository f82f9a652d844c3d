"""Issue 17, item 7 (part): `urbansg query --server ADDR` sends read-only SQL through the Sql call, so SQL works
against a live server that holds its DuckDB file (a direct `urbansg query --db` on that file is refused)."""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np

from helpers import READER_TOKEN, TOKENS
from ingest.client import AgentClient


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "urbansg.cli", "query", *args], capture_output=True, text=True,
                          timeout=120)


def test_sql_through_a_live_duckdb_server(server):
    srv, address = server
    with AgentClient(address, "a1", TOKENS["a1"]) as client:
        client.register()
        for seq in range(3):
            client.send_keyframe(seq, time.time() + 0.125 * seq, np.eye(4), np.zeros((10, 4), np.float32))
        assert client.flush(30)
    done = _cli("--server", address, "--token", READER_TOKEN, "--format", "csv",
                "SELECT seq, stamp FROM keyframes ORDER BY seq")
    assert done.returncode == 0, done.stderr
    header, *rows = done.stdout.strip().splitlines()
    assert header == "seq,stamp" and [r.split(",")[0] for r in rows] == ["0", "1", "2"]
    stored = {k.seq: k.stamp for k in (srv.store.get_keyframe("a1", s) for s in range(3))}
    assert [float(r.split(",")[1]) for r in rows] == [stored[s] for s in range(3)]  # exact, not rounded
    refused = _cli("--server", address, "--token", READER_TOKEN, "DELETE FROM keyframes")
    assert refused.returncode != 0 and "Traceback" not in refused.stderr
    assert refused.stderr.strip().splitlines()[-1].startswith("error: INVALID_ARGUMENT")
    unauthorised = _cli("--server", address, "--token", TOKENS["a1"], "SELECT 1")
    assert "PERMISSION_DENIED" in unauthorised.stderr and unauthorised.returncode != 0
