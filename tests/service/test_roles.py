"""Issue 16, item 1: `urbansg serve --roles ...` runs any subset of ingest, query, slam and scenegraph, so that on
PostgreSQL the ingest servers and the workers can be separate processes."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from graph_store import open_store
from helpers import TOKENS, synthetic_keyframe
from ingest.client import AgentClient
from urbansg.procs import free_port, wait_healthy
from urbansg.server import SERVICE_NAMES

INGEST_SERVICE = SERVICE_NAMES[0]
QUERY_SERVICE = "urbansg.v1.QueryService"


def stream_and_wait_placed(address: str, pg_url: str, n: int, timeout_s: float = 120.0):
    """Stream ``n`` keyframes of agent a1 to ``address`` (one or several replicas), all acknowledged; return the
    pose revision that placed the last of them."""
    rng = np.random.default_rng(0)
    with AgentClient(address, "a1", TOKENS["a1"]) as client:
        client.register()
        for seq in range(n):
            T = np.eye(4)
            T[0, 3] = 2.0 * seq
            client.send_keyframe(seq, time.time(), T, synthetic_keyframe(rng, 4000))
        assert client.flush(60)
    deadline = time.monotonic() + timeout_s
    with open_store(pg_url) as store:
        while time.monotonic() < deadline:
            latest = store.latest_pose_revision(["a1"])
            if latest is not None and latest.diagnostics.get("consumed_arrival", 0) >= n:
                return latest
            time.sleep(0.5)
    raise AssertionError(f"no revision placed the {n} keyframes within {timeout_s:g} s")


def _health(address: str, service: str):
    stub = health_pb2_grpc.HealthStub(grpc.insecure_channel(address))
    try:
        return health_pb2.HealthCheckResponse.ServingStatus.Name(stub.Check(health_pb2.HealthCheckRequest(service=service),
                                                                            timeout=5).status)
    except grpc.RpcError as exc:
        return exc.code().name


def test_a_query_only_server_answers_no_ingest_and_hosts_no_worker(start_server):
    srv, address = start_server(roles=("query",))
    assert srv.workers == [] and srv.writer is None
    assert (_health(address, QUERY_SERVICE), _health(address, INGEST_SERVICE)) == ("SERVING", "NOT_FOUND")
    with AgentClient(address, "a1", TOKENS["a1"]) as client, pytest.raises(grpc.RpcError) as refused:
        client.register()
    assert refused.value.code() == grpc.StatusCode.UNIMPLEMENTED


def test_an_ingest_only_server_has_no_query_service(start_server):
    srv, address = start_server(roles=("ingest",))
    assert srv.workers == []
    assert (_health(address, INGEST_SERVICE), _health(address, QUERY_SERVICE)) == ("SERVING", "NOT_FOUND")


def test_serve_refuses_an_unknown_role_in_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "urbansg.cli", "serve", "--db", f"duckdb:///{tmp_path / 's.duckdb'}",
                           "--roles", "ingest,slma", "--insecure"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "serve.roles" in done.stderr and "slma" in done.stderr and len(done.stderr.strip().splitlines()) == 1


@pytest.mark.postgres
@pytest.mark.timeout(300)
def test_ingest_and_the_workers_run_in_separate_servers_on_one_postgresql(start_server, pg_url, tmp_path):
    """An ingest+query server takes the agent's keyframes; a second `urbansg serve --roles slam,scenegraph` process
    on the same database places them (its SLAM worker publishes the revision)."""
    ingest, address = start_server(pg_url, roles=("ingest", "query"))
    assert ingest.workers == []
    port = free_port()
    env = {**os.environ, "URBANSG_TOKENS": "a1=unused"}
    log = open(tmp_path / "workers.log", "w")  # a file, not a pipe nobody reads: a full pipe would block it
    workers = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", pg_url, "--listen",
                                f"127.0.0.1:{port}", "--roles", "slam,scenegraph"], env=env,
                               stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        wait_healthy(f"127.0.0.1:{port}", workers, 60)
        assert _health(f"127.0.0.1:{port}", INGEST_SERVICE) == "NOT_FOUND"
        latest = stream_and_wait_placed(address, pg_url, 3)
        assert latest.diagnostics["epoch"] is not None  # written by the elected worker of the second server
    finally:
        workers.terminate()
        workers.wait(30)
        log.close()
