"""Issue 16, item 3: on PostgreSQL new keyframes and pose revisions wake the SLAM worker and the builder through
LISTEN/NOTIFY; with the fallback poll set to two minutes, work is picked up within seconds only if the
notification arrives."""
from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from graph_store import open_store
from graph_store.notify import Waiter, notify
from helpers import keyframe_record
from scenegraph.builder import run_builder_on
from slam.worker import SlamWorker
from test_worker_lifecycle import run_in_thread, wait_until
from urbansg.core.scenegraph_config import SceneGraphConfig
from urbansg.core.slam_config import SlamConfig

FALLBACK_S = 120.0  # far longer than any wait below: only a notification can wake the worker in time


def _keyframes(store, seqs, seed=0):
    rng = np.random.default_rng(seed)
    if store.get_agent("a1") is None:
        store.register_agent("a1")
    store.write_ingest([keyframe_record("a1", s, rng) for s in seqs])


def test_a_waiter_on_duckdb_polls(duckdb_url):
    from graph_store.migrate import upgrade_to_head

    upgrade_to_head(duckdb_url)
    with open_store(duckdb_url) as store:
        waiter = Waiter(store, "ingest")
        started = time.monotonic()
        assert not waiter.listening and waiter.wait(0.2, FALLBACK_S, threading.Event()) is False
        assert time.monotonic() - started < 5.0


@pytest.mark.postgres
def test_a_notification_committed_while_nobody_waits_is_not_slept_through(pg_url):
    from graph_store.migrate import upgrade_to_head

    upgrade_to_head(pg_url)
    with open_store(pg_url) as store:
        waiter = Waiter(store, "ingest")
        try:
            with store.write() as conn:
                notify(conn, "ingest")
            started = time.monotonic()
            assert waiter.listening and waiter.wait(0.05, FALLBACK_S, threading.Event()) is True
            assert time.monotonic() - started < 5.0
        finally:
            waiter.close()


@pytest.mark.postgres
def test_new_keyframes_wake_the_slam_worker(pg_url):
    from graph_store.migrate import upgrade_to_head

    upgrade_to_head(pg_url)
    with open_store(pg_url) as store, open_store(pg_url) as worker_store:
        stop = threading.Event()
        running, raised = run_in_thread(SlamWorker(worker_store, SlamConfig(wake_fallback_s=FALLBACK_S)).run, stop)
        try:
            time.sleep(1.5)  # idle: waiting on LISTEN
            _keyframes(store, range(3))
            written = time.monotonic()
            wait_until(lambda: store.latest_pose_revision() is not None, 10, "the revision of the new keyframes")
            print(f"revision {time.monotonic() - written:.2f} s after the keyframes' commit")
        finally:
            stop.set()
            running.join(30)
    assert not raised


@pytest.mark.postgres
def test_a_pose_revision_wakes_the_builder(pg_url):
    from graph_store.migrate import upgrade_to_head

    upgrade_to_head(pg_url)
    base = SceneGraphConfig()
    config = dataclasses.replace(base, builder=dataclasses.replace(base.builder, wake_fallback_s=FALLBACK_S))
    with open_store(pg_url) as store, open_store(pg_url) as builder_store:
        stop = threading.Event()
        running, raised = run_in_thread(run_builder_on, builder_store, stop, 0.05, config)
        try:
            time.sleep(1.5)
            _keyframes(store, range(3))
            SlamWorker(store, SlamConfig()).step()
            written = time.monotonic()
            wait_until(lambda: store.current_graph_revision() > 0, 10, "the builder's revision")
            print(f"graph revision {time.monotonic() - written:.2f} s after the pose revision's commit")
        finally:
            stop.set()
            running.join(30)
    assert not raised


@pytest.mark.postgres
def test_a_broadcast_wakes_its_waiters_once_per_notification(pg_url):
    from graph_store.migrate import upgrade_to_head

    upgrade_to_head(pg_url)
    with open_store(pg_url) as store:
        changes = store.changes("pose_revisions")
        assert changes.listening and store.changes("pose_revisions") is changes  # one per store and channel
        seen = changes.generation
        with store.write() as conn:
            notify(conn, "pose_revisions")
        started = time.monotonic()
        changes.wait(seen, 0.05, FALLBACK_S, threading.Event())
        assert changes.generation == seen + 1 and time.monotonic() - started < 5.0


@pytest.mark.postgres
@pytest.mark.timeout(120)
def test_a_transforms_stream_is_woken_by_the_slam_revision(start_server, pg_url, monkeypatch):
    """With the streams' fallback at two minutes, a subscriber gets a new revision within seconds only through the
    notification its commit sends."""
    from helpers import READER_TOKEN
    from ingest.client import channel_for
    from ingest.servicers import TransformsServicer
    from urbansg.v1 import transforms_pb2, transforms_pb2_grpc

    monkeypatch.setattr(TransformsServicer, "fallback_s", FALLBACK_S)
    srv, address = start_server(pg_url, roles=("ingest",))
    stub = transforms_pb2_grpc.TransformsServiceStub(channel_for(address, READER_TOKEN))
    stream = stub.Subscribe(transforms_pb2.SubscribeTransformsRequest(), timeout=60)
    time.sleep(1.5)  # the stream has read nothing and waits
    with open_store(pg_url) as store:
        _keyframes(store, range(3))
        SlamWorker(store, SlamConfig()).step()
        committed = time.monotonic()
    first = next(iter(stream))
    latency = time.monotonic() - committed
    stream.cancel()
    print(f"transforms stream woken {latency:.2f} s after the revision's commit")
    assert first.revision >= 1 and latency < 5.0
