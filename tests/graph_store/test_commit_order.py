"""Two ingest servers writing at once must not let a keyframe's arrival number (or an observation's obs_id) become
visible after a larger one: the workers go on after the last number they saw, so such a keyframe would never be
placed (the fleet benchmark found it: docs/DEPLOY.md). Here the race is made deterministic: one writer holds its
transaction open after drawing its numbers while another writes."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import graph_store.store as store_module
from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from helpers import keyframe_record, observation_batch

pytestmark = pytest.mark.postgres


def test_a_cursor_over_arrival_never_skips_a_keyframe_of_a_slower_writer(pg_url, monkeypatch):
    upgrade_to_head(pg_url)
    rng = np.random.default_rng(0)
    with open_store(pg_url) as setup:
        setup.register_agent("a1")
    slow, fast, reader = (open_store(pg_url) for _ in range(3))  # two "replicas" and the SLAM worker's reads
    hold, drawn = threading.Event(), threading.Event()
    original = store_module._IngestPlan._write_batches

    def write_batches_slowly(plan):
        original(plan)
        if threading.current_thread().name == "slow":
            drawn.set()  # its keyframe and observations have their numbers; the commit waits
            hold.wait(10)

    monkeypatch.setattr(store_module._IngestPlan, "_write_batches", write_batches_slowly)
    try:
        writers = [threading.Thread(target=slow.write_ingest, name="slow",
                                    args=([keyframe_record("a1", 0, rng), observation_batch("a1", 0)],)),
                   threading.Thread(target=fast.write_ingest, name="fast",
                                    args=([keyframe_record("a1", 1, rng)],))]
        writers[0].start()
        assert drawn.wait(10)
        writers[1].start()
        time.sleep(1.0)  # the fast writer has had time to commit, if anything lets it
        seen = reader.keyframes_after(0, with_scans=False)
        cursor = max((k.arrival for k in seen), default=0)
        hold.set()
        for writer in writers:
            writer.join(20)
        later = reader.keyframes_after(cursor, with_scans=False)
        consumed = sorted(k.seq for k in seen + later)
        assert consumed == [0, 1], f"seen while the slow writer was open: {[k.seq for k in seen]}; after: " \
                                   f"{[k.seq for k in later]}"
        arrivals = {k.seq: k.arrival for k in reader.keyframes_after(0, with_scans=False)}
        assert arrivals[0] < arrivals[1]  # numbers in commit order
    finally:
        hold.set()
        for s in (slow, fast, reader):
            s.close()
