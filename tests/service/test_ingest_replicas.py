"""Issue 16, item 2: stateless ingest replicas on one PostgreSQL database. Idempotency and conflict detection hold
across replicas, and an agent client given several addresses fails over when its server is SIGKILLed: nothing
acknowledged is lost, nothing is stored twice."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import grpc
import numpy as np
import pytest

from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from helpers import TOKENS
from ingest.client import AgentClient, channel_for, keyframe_request
from urbansg.procs import free_port, wait_healthy
from urbansg.v1 import ingest_pb2, ingest_pb2_grpc

pytestmark = pytest.mark.postgres
NOW = time.time()


def _scan(seed: int, n: int = 300) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 10, (n, 4)).astype(np.float32)


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def _replica(pg_url: str, log_path) -> tuple[subprocess.Popen, str]:
    """`urbansg serve --roles ingest` on a free port (output to a file: a pipe nobody reads would block it)."""
    port = free_port()
    env = {**os.environ, "URBANSG_TOKENS": ",".join(f"{a}={t}" for a, t in TOKENS.items())}
    process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", pg_url, "--listen",
                                f"127.0.0.1:{port}", "--roles", "ingest"], env=env,
                               stdout=open(log_path, "w"), stderr=subprocess.STDOUT)
    wait_healthy(f"127.0.0.1:{port}", process, 60)
    return process, f"127.0.0.1:{port}"


@pytest.fixture
def replicas(pg_url, tmp_path):
    upgrade_to_head(pg_url)
    started = [_replica(pg_url, tmp_path / f"replica{i}.log") for i in range(2)]
    yield started
    for process, _ in started:
        if process.poll() is None:
            process.terminate()
            process.wait(30)


def test_the_same_key_sent_to_two_replicas_is_stored_once_and_a_conflict_is_refused(replicas, pg_url):
    (_, first), (_, second) = replicas
    stubs = [ingest_pb2_grpc.IngestServiceStub(channel_for(a, TOKENS["a1"])) for a in (first, second)]
    stubs[0].RegisterAgent(ingest_pb2.RegisterAgentRequest(agent_id="a1"), timeout=10)
    request = keyframe_request("a1", 0, NOW, _pose(0.0), _scan(1))
    assert stubs[0].Submit(request, timeout=10).duplicate is False
    again = stubs[1].Submit(request, timeout=10)  # the other replica: the same message is a duplicate
    assert again.code == 0 and again.duplicate is True
    with pytest.raises(grpc.RpcError) as conflict:
        stubs[1].Submit(keyframe_request("a1", 0, NOW, _pose(0.0), _scan(2)), timeout=10)
    assert conflict.value.code() == grpc.StatusCode.ALREADY_EXISTS
    with open_store(pg_url) as store:
        assert store.keyframe_counts() == {"a1": 1}
        np.testing.assert_array_equal(store.get_keyframe("a1", 0).points(), _scan(1))


@pytest.mark.timeout(300)
def test_the_client_fails_over_to_another_replica_when_its_server_is_sigkilled(replicas, pg_url):
    (first_process, first), (_, second) = replicas
    n = 40
    with AgentClient(f"{first},{second}", "a1", TOKENS["a1"]) as client:
        client.register()
        assert client.address == first
        for seq in range(n):
            client.send_keyframe(seq, NOW + seq, _pose(2.0 * seq), _scan(seq))
            if seq == n // 3:
                assert client.flush(60)  # some acknowledged by the first replica ...
                acked_before = client.stats.acked
            if seq == n // 2:
                first_process.send_signal(signal.SIGKILL)  # ... and some in flight when it dies
        assert client.flush(120), f"{client.pending()} messages never acknowledged"
        stats = client.stats
    assert stats.rejected == [] and stats.acked == n and acked_before > 0
    assert stats.failovers >= 1 and client.address == second
    with open_store(pg_url) as store:
        assert store.keyframe_counts() == {"a1": n}  # each stored once (the key is (agent, seq))
        for seq in (0, n // 2, n - 1):
            np.testing.assert_array_equal(store.get_keyframe("a1", seq).points(), _scan(seq))


@pytest.mark.timeout(300)
def test_the_transforms_follower_fails_over_to_another_replica(replicas, pg_url):
    """An agent's transforms stream, given both replicas, resubscribes on the second when the first is SIGKILLed
    and gets the revisions written after, from the one it saw last."""
    from ingest.transforms_client import TransformsFollower
    from urbansg.core.records import AgentTransformRecord

    (first_process, first), (_, second) = replicas

    def wait_for(follower, revision, timeout_s=30.0):
        deadline = time.monotonic() + timeout_s
        while (follower.latest is None or follower.latest.revision < revision) and time.monotonic() < deadline:
            time.sleep(0.05)
        return follower.latest

    with open_store(pg_url) as store:
        store.register_agent("a1")
        follower = TransformsFollower(f"{first},{second}", "a1", TOKENS["a1"]).start()
        try:
            one = store.write_pose_revision("test", [AgentTransformRecord("a1", "map-1", _pose(1.0))], [])
            assert wait_for(follower, one).revision == one and follower.address == first
            first_process.send_signal(signal.SIGKILL)
            first_process.wait(30)
            two = store.write_pose_revision("test", [AgentTransformRecord("a1", "map-1", _pose(2.0))], [])
            latest = wait_for(follower, two)
        finally:
            follower.close()
    assert latest.revision == two and latest.T_world_odom[0, 3] == 2.0
    assert follower.failovers >= 1 and follower.address == second
