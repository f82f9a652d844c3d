"""Issue 17, item 7 (part): the operators' Prometheus endpoint of `urbansg serve --metrics`, scraped during a real
ingest: counts by outcome and code, ack and query latencies, the write queue and the workers' backlog."""
from __future__ import annotations

import os
import subprocess
import sys
import time
import urllib.request

import grpc
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from api.client import QueryClient
from helpers import READER_TOKEN, TOKENS, make_settings
from ingest.client import AgentClient, keyframe_request
from test_roles import stream_and_wait_placed
from urbansg.core.results import NodeQuery
from urbansg.procs import free_port, wait_healthy


def scrape(address: str) -> dict[tuple[str, tuple], float]:
    """{(sample name, sorted labels): value} of the endpoint's text format, parsed by prometheus_client itself."""
    text = urllib.request.urlopen(f"http://{address}/metrics", timeout=10).read().decode()
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


@pytest.fixture
def metered_server(duckdb_url):
    """An ingest + query server (no workers: every keyframe stays unplaced) with its metrics endpoint."""
    from graph_store import open_store
    from graph_store.migrate import upgrade_to_head
    from urbansg.core.config import ServeSettings
    from urbansg.server import IngestServer

    upgrade_to_head(duckdb_url)
    metrics = f"127.0.0.1:{free_port()}"
    settings = make_settings(duckdb_url).model_copy(
        update={"serve": ServeSettings(roles=("ingest", "query"), metrics=metrics)})
    server = IngestServer(settings, open_store(duckdb_url)).start()
    yield f"127.0.0.1:{server.port}", metrics
    server.stop(grace_s=1.0)


def test_the_endpoint_counts_what_the_server_answered(metered_server):
    address, metrics = metered_server
    rng = np.random.default_rng(0)
    n = 5
    with AgentClient(address, "a1", TOKENS["a1"]) as client:
        client.register()
        for seq in range(n):
            client.send_keyframe(seq, time.time(), np.eye(4), rng.normal(0, 5, (500, 4)).astype(np.float32))
        client.send_keyframe(0, time.time(), np.eye(4), rng.normal(0, 5, (500, 4)).astype(np.float32))  # conflict
        client.send(keyframe_request("a1", 99, 1.0, np.eye(4), rng.normal(0, 5, (50, 4)).astype(np.float32)))  # stamp
        assert client.flush(30)
    with QueryClient(address, READER_TOKEN) as reader:
        reader.find_nodes(NodeQuery(near=(0.0, 0.0), k=3))
        with pytest.raises(grpc.RpcError):
            reader.find_nodes(NodeQuery(near=(0.0, 0.0), k=0, radius=-1.0))
    got = scrape(metrics)
    assert got[("urbansg_ingest_messages_total", (("kind", "keyframe"), ("outcome", "stored")))] == n
    assert got[("urbansg_ingest_messages_total", (("kind", "keyframe"), ("outcome", "already_exists")))] == 1
    assert got[("urbansg_ingest_messages_total", (("kind", "keyframe"), ("outcome", "out_of_range")))] == 1
    assert got[("urbansg_ingest_ack_seconds_count", ())] == n + 2
    assert got[("urbansg_query_seconds_count", (("code", "OK"), ("method", "find_nodes")))] == 1
    assert got[("urbansg_query_seconds_count", (("code", "INVALID_ARGUMENT"), ("method", "find_nodes")))] == 1
    assert got[("urbansg_slam_unplaced_keyframes", ())] == n
    assert got[("urbansg_ingest_write_queue_depth", ())] == 0


@pytest.mark.postgres
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_backlog_drains_as_the_workers_place_keyframes(pg_url, tmp_path):
    """A whole `urbansg serve` on PostgreSQL with its workers: once they have placed the keyframes and built on the
    revision, the scraped backlog is zero."""
    from graph_store.migrate import upgrade_to_head

    upgrade_to_head(pg_url)
    port, metrics = free_port(), f"127.0.0.1:{free_port()}"
    env = {**os.environ, "URBANSG_TOKENS": ",".join(f"{a}={t}" for a, t in TOKENS.items())}
    log = open(tmp_path / "serve.log", "w")
    process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", pg_url, "--listen",
                                f"127.0.0.1:{port}", "--metrics", metrics], env=env, stdout=log,
                               stderr=subprocess.STDOUT)
    try:
        wait_healthy(f"127.0.0.1:{port}", process, 60)
        stream_and_wait_placed(f"127.0.0.1:{port}", pg_url, 3)
        deadline = time.monotonic() + 60
        while (got := scrape(metrics))[("urbansg_builder_unapplied_pose_revisions", ())] > 0:
            assert time.monotonic() < deadline, "the builder never caught up"
            time.sleep(0.5)
        assert got[("urbansg_slam_unplaced_keyframes", ())] == 0
        assert got[("urbansg_ingest_messages_total", (("kind", "keyframe"), ("outcome", "stored")))] == 3
    finally:
        process.terminate()
        process.wait(30)
        log.close()


def test_a_metrics_address_in_use_is_one_line(tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        address = f"127.0.0.1:{taken.getsockname()[1]}"
        done = subprocess.run([sys.executable, "-m", "urbansg.cli", "serve", "--db",
                               f"duckdb:///{tmp_path / 's.duckdb'}", "--upgrade", "--insecure", "--listen",
                               f"127.0.0.1:{free_port()}", "--metrics", address], capture_output=True, text=True,
                              timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "serve.metrics" in done.stderr.strip().splitlines()[-1]


def test_serve_logs_json_lines_that_parse(tmp_path):
    """`--log-format json`: every line the server writes is one JSON object (a collector can read it)."""
    import json

    port = free_port()
    log = open(tmp_path / "serve.log", "w")
    process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", f"duckdb:///{tmp_path / 's.duckdb'}",
                                "--upgrade", "--insecure", "--roles", "ingest,query", "--listen", f"127.0.0.1:{port}",
                                "--log-format", "json", "--log-level", "info"], stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_healthy(f"127.0.0.1:{port}", process, 60)
    finally:
        process.terminate()
        process.wait(30)
        log.close()
    lines = [line for line in (tmp_path / "serve.log").read_text().splitlines() if line.strip()]
    records = [json.loads(line) for line in lines if line.startswith("{")]
    assert records and len(records) == len(lines) - 1  # all but the "urbansg serving ..." line on stdout
    assert {"time", "level", "logger", "message"} <= set(records[0])
    assert any("serving ingest,query" in r["message"] for r in records)


def test_a_bad_log_level_is_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "urbansg.cli", "serve", "--db", f"duckdb:///{tmp_path / 's.duckdb'}",
                           "--insecure", "--log-level", "loud"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "log.level" in done.stderr and len(done.stderr.strip().splitlines()) == 1
