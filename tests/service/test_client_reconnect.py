"""The agent client loses nothing across a reconnect, even when its thread is descheduled at the worst moment.

Found by the fault-injection suite on a loaded machine: the broken stream's request generator had dequeued a
message but not yet recorded it when the next stream took its resend snapshot; it then recorded it and handed it
to the dead call, so it was never sent again (flush never returned). Reproduced deterministically by pausing the
generator once between dequeuing and recording.
"""
from __future__ import annotations

import queue
import signal
import threading
import time

import numpy as np
import pytest

from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from helpers import TOKENS
from ingest.client import AgentClient
from test_crash_recovery import start_server_process
from urbansg.procs import free_port

pytestmark = pytest.mark.slow


class PausingQueue(queue.Queue):
    """A send queue whose next get() stalls for a second after taking its item (a descheduled thread)."""

    def __init__(self, maxsize: int):
        super().__init__(maxsize)
        self.pause = threading.Event()

    def get(self, block=True, timeout=None):
        item = super().get(block, timeout)
        if self.pause.is_set():
            self.pause.clear()
            time.sleep(1.0)  # out of the queue, not yet recorded as unacknowledged
        return item


def test_a_message_dequeued_by_a_dying_stream_is_sent_by_the_next_one(tmp_path):
    url = f"duckdb:///{tmp_path / 'race.duckdb'}"
    upgrade_to_head(url)
    port = free_port()
    server = start_server_process(url, port)
    client = AgentClient(f"127.0.0.1:{port}", "a1", TOKENS["a1"], reconnect_backoff_s=0.05, max_backoff_s=0.5)
    client._send_queue = stalling = PausingQueue(maxsize=256)
    points, stamp = np.ones((100, 4), np.float32), time.time()
    try:
        client.register()
        for seq in range(5):
            client.send_keyframe(seq, stamp + seq, np.eye(4), points)
        assert client.flush(60)
        stalling.pause.set()
        client.send_keyframe(5, stamp + 5, np.eye(4), points)  # taken by the generator, which then stalls
        time.sleep(0.2)
        server.send_signal(signal.SIGKILL)
        server.wait()
        server = start_server_process(url, port)
        client.send_keyframe(6, stamp + 6, np.eye(4), points)
        assert client.flush(60), f"{client.pending()} message(s) never sent again"
        assert client.stats.acked == 7 and not client.stats.rejected
    finally:
        client.close(5)
        server.send_signal(signal.SIGTERM)
        server.wait(60)
    with open_store(url) as store:
        assert store.keyframe_counts() == {"a1": 7}
