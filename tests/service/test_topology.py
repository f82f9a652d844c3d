"""Issue 16, item 5 (part): `python -m urbansg.topology up` brings two ingest replicas (the first answers queries)
and two worker servers up on one PostgreSQL database; agents fail over between the replicas; `down` stops all."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from api.client import QueryClient
from graph_store import open_store
from helpers import READER_TOKEN, TOKENS
from test_roles import QUERY_SERVICE, _health, stream_and_wait_placed
from urbansg import pgcluster
from urbansg.core.errors import ConfigError
from urbansg.server import STANDBY_HEALTH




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


@pytest.mark.postgres
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_topology_with_a_standby_answers_queries_from_it(tmp_path):
    """`up --standby` without --db: a primary and a streaming standby cluster of its own, the query server on the
    standby; it answers a revision the builder wrote on the primary; `down` removes both clusters."""
    try:
        pgcluster.major_version()
    except ConfigError as exc:
        pytest.skip(str(exc))
    env = {**os.environ, "URBANSG_TOKENS": ",".join(f"{a}={t}" for a, t in TOKENS.items()) + f",*analyst={READER_TOKEN}"}
    folder = tmp_path / "fleet"
    started = subprocess.run([sys.executable, "-m", "urbansg.topology", "up", "--standby", "--dir", str(folder)],
                             env=env, capture_output=True, text=True, timeout=240)
    assert started.returncode == 0, started.stderr
    layout = json.loads((folder / "topology.json").read_text())
    try:
        servers = {s["name"]: s for s in layout["servers"]}
        assert [s["roles"] for s in layout["servers"]] == ["ingest", "ingest", "query", "slam,scenegraph",
                                                          "slam,scenegraph"]
        assert servers["query0"]["db"] == layout["standby_db"] != layout["db"]
        assert _health(servers["query0"]["address"], STANDBY_HEALTH) == "SERVING"
        assert _health(servers["ingest0"]["address"], QUERY_SERVICE) == "NOT_FOUND"
        replicas = f"{servers['ingest0']['address']},{servers['ingest1']['address']}"
        stream_and_wait_placed(replicas, layout["db"], 3)
        with open_store(layout["db"]) as primary:
            deadline = time.monotonic() + 60
            while (revision := primary.current_graph_revision()) == 0:
                assert time.monotonic() < deadline, "the builder wrote no graph revision"
                time.sleep(0.5)
            count = primary.count_rows("keyframes")
        with QueryClient(servers["query0"]["address"], READER_TOKEN, timeout_s=30) as on_standby:
            answer = on_standby.sql("SELECT count(*) FROM keyframes", min_revision=revision)
        assert answer.revision >= revision and answer.rows == ((str(count),),)
    finally:
        stopped = subprocess.run([sys.executable, "-m", "urbansg.topology", "down", "--dir", str(folder)],
                                 capture_output=True, text=True, timeout=120)
    assert stopped.returncode == 0 and "stopped 5 servers" in stopped.stdout, stopped.stderr
    assert len(layout["clusters"]) == 2
    assert not any(pgcluster.exists(pgcluster.Cluster(**c)) for c in layout["clusters"])
