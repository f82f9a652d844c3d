"""Issue 16's loss targets, as a long test (marker ``faults``: ``make test-faults``): 20 SIGKILLs of ingest
replicas under a live agent stream and 5 of the SLAM leader with a standby: nothing acknowledged is lost, nothing
is stored twice, every keyframe is consumed once and revisions stay in epoch order."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from graph_store import open_store, slam_tables
from graph_store.migrate import upgrade_to_head
from graph_store.worker_lock import holder_is, lease_holder
from helpers import TOKENS
from ingest.client import AgentClient
from urbansg.procs import free_port, wait_healthy

pytestmark = [pytest.mark.faults, pytest.mark.postgres]


def _serve(pg_url: str, port: int, log) -> subprocess.Popen:
    env = {**os.environ, "URBANSG_TOKENS": ",".join(f"{a}={t}" for a, t in TOKENS.items())}
    process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", pg_url, "--listen",
                                f"127.0.0.1:{port}", "--roles", "ingest"], env=env, stdout=log, stderr=subprocess.STDOUT)
    wait_healthy(f"127.0.0.1:{port}", process, 60)
    return process


def _slam(pg_url: str, log) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "urbansg.cli", "slam", "--db", pg_url, "--wait"],
                            stdout=log, stderr=subprocess.STDOUT)


@pytest.mark.timeout(900)
def test_20_replica_kills_and_5_leader_kills_lose_nothing_acknowledged(pg_url, tmp_path):
    upgrade_to_head(pg_url)
    log = open(tmp_path / "servers.log", "w")
    ports = [free_port(), free_port()]
    replicas = [_serve(pg_url, port, log) for port in ports]
    workers = [_slam(pg_url, log), _slam(pg_url, log)]
    sent: dict[int, np.ndarray] = {}
    done = threading.Event()
    rng = np.random.default_rng(0)

    def stream(client: AgentClient) -> None:
        seq = 0
        while not done.is_set():
            points = rng.normal(0, 10, (300, 4)).astype(np.float32)
            T = np.eye(4)
            T[0, 3] = 2.0 * seq
            sent[seq] = points
            client.send_keyframe(seq, 1.7e9 + seq, T, points)
            seq += 1
            time.sleep(0.05)

    try:
        with AgentClient(",".join(f"127.0.0.1:{p}" for p in ports), "a1", TOKENS["a1"], max_attempts=None,
                         retry_timeout_s=None) as client, open_store(pg_url) as store:
            client.register()
            streaming = threading.Thread(target=stream, args=(client,), daemon=True)
            streaming.start()
            leader_kills = 0
            for kill in range(20):
                i = kill % 2
                time.sleep(0.7)
                replicas[i].send_signal(signal.SIGKILL)
                replicas[i].wait(10)
                if kill % 4 == 3 and leader_kills < 5:  # every fourth round also the SLAM leader
                    holder = lease_holder(store, "slam")
                    leader = next((w for w in workers if w.poll() is None and holder_is(holder, w.pid)), None)
                    if leader is not None:
                        leader.send_signal(signal.SIGKILL)
                        leader.wait(10)
                        workers[workers.index(leader)] = _slam(pg_url, log)  # back as the standby
                        leader_kills += 1
                replicas[i] = _serve(pg_url, ports[i], log)
            done.set()
            streaming.join(30)
            assert client.flush(180), f"{client.pending()} messages never acknowledged"
            stats = client.stats
            n = len(sent)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and len(slam_tables.consumed_keyframes(store)) < n:
                time.sleep(0.5)
            consumed = sorted(k.seq for k in slam_tables.consumed_keyframes(store))
            epochs = [r.diagnostics.get("epoch") for r in store.pose_revisions_after(0, limit=100_000)]
            counts = store.keyframe_counts()
            stored_ok = all(np.array_equal(store.get_keyframe("a1", s).points(), p) for s, p in sent.items())
    finally:
        done.set()
        for process in (*replicas, *workers):
            if process.poll() is None:
                process.terminate()
                process.wait(30)
        log.close()
    print(f"{n} keyframes, {stats.failovers} failovers, {stats.resent} resent, {stats.duplicates} duplicates, "
          f"{leader_kills} leader kills, epochs {sorted(set(epochs))}")
    assert stats.rejected == [] and stats.acked == n and stats.failovers >= 20
    assert counts == {"a1": n} and stored_ok  # every acknowledged keyframe stored, once, with its bytes
    assert leader_kills == 5 and consumed == list(range(n))  # each consumed once across the leaders
    assert epochs == sorted(epochs) and len(set(epochs)) >= 6
