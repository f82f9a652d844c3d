"""The ingest core without the network: overload and the server-side default deadline."""
from __future__ import annotations

import time
from concurrent.futures import Future

import grpc
import numpy as np

from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from ingest.auth import INSECURE_PRINCIPAL
from ingest.client import keyframe_request
from ingest.servicers import IngestCore
from ingest.writer import IngestWriter
from urbansg.core.config import IngestSettings


def _request(seq: int):
    return keyframe_request("a1", seq, time.time(), np.eye(4), np.ones((10, 4), np.float32))


def test_full_write_queue_answers_resource_exhausted_fast(duckdb_url):
    upgrade_to_head(duckdb_url)
    with open_store(duckdb_url) as store:
        writer = IngestWriter(store, queue_size=1, queue_wait_s=0.05)  # not started: nothing drains the queue
        core = IngestCore(writer, IngestSettings())
        assert isinstance(core.start(_request(0), INSECURE_PRINCIPAL), Future)
        started = time.monotonic()
        answer = core.start(_request(1), INSECURE_PRINCIPAL)
        assert answer.code == grpc.StatusCode.RESOURCE_EXHAUSTED and "resend" in answer.message
        assert time.monotonic() - started < 0.5


def test_unconfirmed_write_hits_the_deadline(duckdb_url):
    core = IngestCore(writer=None, limits=IngestSettings())
    started = time.monotonic()
    answer = core.finish(Future(), timeout=0.2)
    assert answer.code == grpc.StatusCode.DEADLINE_EXCEEDED
    assert 0.15 < time.monotonic() - started < 1.0


def test_writer_commits_groups_and_survives_a_poisoned_record(duckdb_url):
    from helpers import keyframe_record

    upgrade_to_head(duckdb_url)
    rng = np.random.default_rng(0)
    with open_store(duckdb_url) as store:
        store.register_agent("a1")
        writer = IngestWriter(store, queue_size=100, batch_max=10)
        good = [keyframe_record("a1", s, rng) for s in range(5)]
        poisoned = keyframe_record("a1", 99, rng)
        poisoned = type(poisoned)(**{**poisoned.__dict__, "n_points": 0})  # violates the CHECK constraint
        futures = [writer.submit(r) for r in (*good[:2], poisoned, *good[2:])]
        writer.start()
        results = [f.exception(5) or f.result() for f in futures]
        writer.stop()
        assert [getattr(r, "status", None) and r.status.value for r in results] == \
            ["stored", "stored", None, "stored", "stored", "stored"]
        assert store.keyframe_counts() == {"a1": 5}
