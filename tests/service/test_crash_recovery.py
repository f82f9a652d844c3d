"""The server as a real process: SIGKILL mid-stream, SIGTERM drain, and the single-writer lock."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from helpers import TOKENS
from ingest.client import AgentClient
from urbansg.procs import free_port, wait_healthy

pytestmark = pytest.mark.slow


def start_server_process(db_url: str, port: int) -> subprocess.Popen:
    env = {**os.environ, "URBANSG_TOKENS": ",".join(f"{a}={t}" for a, t in TOKENS.items())}
    process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", db_url,
                                "--listen", f"127.0.0.1:{port}", "--no-slam", "--no-scenegraph"], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_healthy(f"127.0.0.1:{port}", process)
    return process


def scan(seq: int) -> np.ndarray:
    return np.random.default_rng(seq).normal(0, 10, (2000, 4)).astype(np.float32)


def test_sigkill_mid_stream_loses_no_acknowledged_keyframe(tmp_path):
    url = f"duckdb:///{tmp_path / 'crash.duckdb'}"
    upgrade_to_head(url)
    port = free_port()
    acked_seqs: set[int] = set()
    rng = np.random.default_rng(7)
    process = start_server_process(url, port)
    client = AgentClient(f"127.0.0.1:{port}", "a1", TOKENS["a1"], reconnect_backoff_s=0.05, max_backoff_s=0.5)
    client.register()
    seq = 0
    now = time.time()
    for kill in range(4):
        for _ in range(int(rng.integers(30, 80))):
            client.send_keyframe(seq, now + seq, np.eye(4), scan(seq))
            seq += 1
        time.sleep(float(rng.uniform(0.05, 0.4)))  # kill while messages are in flight
        process.send_signal(signal.SIGKILL)
        process.wait(10)
        process = start_server_process(url, port)
    for _ in range(20):
        client.send_keyframe(seq, now + seq, np.eye(4), scan(seq))
        seq += 1
    assert client.flush(90), f"{client.pending()} messages never acknowledged"
    assert client.stats.rejected == []
    assert client.stats.acked == seq and client.stats.reconnects >= 1
    client.close()
    process.send_signal(signal.SIGTERM)
    assert process.wait(30) == 0
    with open_store(url) as store:  # opens cleanly, nothing duplicated, every scan intact
        assert store.keyframe_counts() == {"a1": seq}
        keyframes = store.keyframes_after(0, limit=10_000)
        assert sorted(k.seq for k in keyframes) == list(range(seq))
        for k in keyframes[:: max(1, seq // 25)]:
            np.testing.assert_array_equal(k.points(), scan(k.seq))


def test_sigterm_drains_in_flight_calls(tmp_path):
    url = f"duckdb:///{tmp_path / 'drain.duckdb'}"
    upgrade_to_head(url)
    port = free_port()
    process = start_server_process(url, port)
    client = AgentClient(f"127.0.0.1:{port}", "a2", TOKENS["a2"])
    client.register()
    now = time.time()
    for seq in range(100):
        client.send_keyframe(seq, now + seq, np.eye(4), scan(seq))
    time.sleep(0.2)
    process.send_signal(signal.SIGTERM)
    assert process.wait(30) == 0
    acked = client.stats.acked
    client._closing.set()
    with open_store(url) as store:
        stored = store.keyframe_counts().get("a2", 0)
    assert stored >= acked  # every acknowledged keyframe survived the shutdown


def test_second_writer_process_fails_at_once_with_a_clear_message(tmp_path):
    url = f"duckdb:///{tmp_path / 'locked.duckdb'}"
    upgrade_to_head(url)
    with open_store(url):
        started = time.monotonic()
        result = subprocess.run([sys.executable, "-m", "urbansg.cli", "db", "current", "--db", url],
                                capture_output=True, text=True, timeout=60)
        elapsed = time.monotonic() - started
    assert result.returncode != 0
    assert "open for writing in another process" in result.stderr
    assert "Traceback" not in result.stderr
    assert elapsed < 15
