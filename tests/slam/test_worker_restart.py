"""Kill -9 the worker process mid-way, restart it: the same graph, no keyframe skipped or applied twice."""
from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from graph_store import open_store, slam_tables
from graph_store.migrate import upgrade_to_head
from urbansg.core.slam_config import SlamConfig
from urbansg.evaluation.slam_sim import write_keyframes
from slam.worker import SlamWorker
from slam_testkit import SUBSET

pytestmark = pytest.mark.slow
CONFIG = SlamConfig(batch_keyframes=8)


def _start(url: str, config_path) -> tuple[subprocess.Popen, queue.Queue]:
    process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "--config", str(config_path), "slam", "--db", url],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "PYTHONUNBUFFERED": "1"})
    arrivals: queue.Queue = queue.Queue()

    def pump():
        for line in process.stderr:
            m = re.search(r"consumed arrival (\d+)", line)
            if m:
                arrivals.put(int(m.group(1)))

    threading.Thread(target=pump, daemon=True).start()
    return process, arrivals


def _wait_for(arrivals: queue.Queue, at_least: int, timeout_s: float = 60.0) -> int:
    while True:
        seen = arrivals.get(timeout=timeout_s)
        if seen >= at_least:
            return seen


def test_sigkill_mid_way_and_restart_gives_the_same_graph(sim_keyframes, subset_run, duckdb_url, tmp_path):
    records = sim_keyframes.records[:SUBSET]
    reference = subset_run
    assert reference.loop_edges, "the window must contain loop closures for the test to mean anything"
    upgrade_to_head(duckdb_url)
    with open_store(duckdb_url) as store:
        write_keyframes(store, records)
    config_path = tmp_path / "urbansg.toml"
    config_path.write_text(f"[slam]\nbatch_keyframes = {CONFIG.batch_keyframes}\n")  # the worker reads its section

    for kill_after in (30, 70):  # kill twice: once before and once after the maps joined
        process, arrivals = _start(duckdb_url, config_path)
        _wait_for(arrivals, kill_after)
        process.send_signal(signal.SIGKILL)
        process.wait(10)
    process, arrivals = _start(duckdb_url, config_path)
    _wait_for(arrivals, len(records))
    process.send_signal(signal.SIGTERM)
    assert process.wait(30) == 0

    with open_store(duckdb_url) as store:
        consumed = slam_tables.consumed_keyframes(store)
        assert [c.arrival for c in consumed] == list(range(1, len(records) + 1))  # none skipped, none twice
        edges = slam_tables.loop_edges(store)
        worker = SlamWorker(store, CONFIG)
        worker.restore()
    key = lambda e: (e.target_agent, e.target_seq, e.source_agent, e.source_seq)  # noqa: E731
    assert [key(e) for e in edges] == [key(e) for e in reference.loop_edges]
    for stored, ref in zip(edges, reference.loop_edges):
        np.testing.assert_allclose(stored.T_target_source, ref.T_target_source, atol=1e-9)
    keys, T = worker.engine.poses()
    ref_keys, ref_T = reference.poses()
    np.testing.assert_array_equal(keys, ref_keys)
    np.testing.assert_allclose(T, ref_T, atol=1e-6)
    assert worker.engine.maps.snapshot() == reference.maps.snapshot()
