"""Issue 16, item 5 (part): `python -m urbansg.topology up` brings two ingest replicas (the first answers queries)
and two worker servers up on one PostgreSQL database; agents fail over between the replicas; `down` stops all."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from helpers import TOKENS
from test_roles import _health, stream_and_wait_placed




@pytest.mark.postgres
@pytest.mark.timeout(300)
def test_the_topology_comes_up_places_keyframes_and_goes_down(pg_url, tmp_path):
    env = {**os.environ, "URBANSG_TOKENS": ",".join(f"{a}={t}" for a, t in TOKENS.items())}
    folder = tmp_path / "fleet"
    started = subprocess.run([sys.executable, "-m", "urbansg.topology", "up", "--db", pg_url, "--dir", str(folder)],
                             env=env, capture_output=True, text=True, timeout=180)
    assert started.returncode == 0, started.stderr
    layout = json.loads((folder / "topology.json").read_text())
    try:
        servers = {s["name"]: s for s in layout["servers"]}
        assert sorted(servers) == ["ingest0", "ingest1", "workers0", "workers1"]
        assert all(_health(s["address"], "") == "SERVING" for s in servers.values())
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            leaders = [n for n in ("workers0", "workers1")
                       if _health(servers[n]["address"], "urbansg.worker.slam.leader") == "SERVING"]
            if leaders:
                break
            time.sleep(0.5)
        assert len(leaders) == 1  # one leads, the other stands by
        replicas = f"{servers['ingest0']['address']},{servers['ingest1']['address']}"
        assert stream_and_wait_placed(replicas, pg_url, 3).diagnostics["consumed_arrival"] == 3
    finally:
        stopped = subprocess.run([sys.executable, "-m", "urbansg.topology", "down", "--dir", str(folder)],
                                 capture_output=True, text=True, timeout=120)
    assert stopped.returncode == 0 and "stopped 4 servers" in stopped.stdout, stopped.stderr
    assert not any(os.path.exists(f"/proc/{s['pid']}") and "Z" not in open(f"/proc/{s['pid']}/stat").read().split()[2]
                   for s in layout["servers"])


def test_the_topology_refuses_duckdb_in_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "urbansg.topology", "up", "--db", f"duckdb:///{tmp_path / 'x.duckdb'}",
                           "--dir", str(tmp_path / "fleet")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stderr.startswith("error: ") and "PostgreSQL" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
