"""Issue 17, item 7 (part): keepalive for long-lived vehicle streams. Clients ping their connection and the server
allows it down to ingest.client_ping_min_s; a client that pings faster than the server allows is cut off (the
control that shows the server's setting is what keeps the stream)."""
from __future__ import annotations

import queue
import time

import grpc
import numpy as np
import pytest

from helpers import TOKENS
from ingest.client import channel_for, keyframe_request
from urbansg.v1 import ingest_pb2, ingest_pb2_grpc


def _idle_stream(address: str, idle_s: float) -> list[int]:
    """Register, send a keyframe, stay silent ``idle_s`` on the open stream (the client pings every 0.5 s), send
    another; the codes of the acks (raises when the stream broke)."""
    channel = channel_for(address, TOKENS["a1"], keepalive_s=0.5)
    stub = ingest_pb2_grpc.IngestServiceStub(channel)
    stub.RegisterAgent(ingest_pb2.RegisterAgentRequest(agent_id="a1"), timeout=10)
    outbox: queue.Queue = queue.Queue()
    scan = np.zeros((10, 4), np.float32)

    def requests():
        while (item := outbox.get()) is not None:
            yield item

    acks = stub.Stream(requests(), timeout=60)
    try:
        outbox.put(keyframe_request("a1", 0, time.time(), np.eye(4), scan))
        codes = [next(acks).code]
        time.sleep(idle_s)
        outbox.put(keyframe_request("a1", 1, time.time(), np.eye(4), scan))
        codes.append(next(acks).code)
        return codes
    finally:
        outbox.put(None)
        channel.close()


@pytest.mark.timeout(120)
def test_a_stream_silent_between_pings_the_server_allows_stays_open(start_server):
    _, address = start_server(client_ping_min_s=0.25)
    assert _idle_stream(address, 5.0) == [0, 0]


@pytest.mark.timeout(120)
def test_pings_faster_than_the_server_allows_cut_the_stream(start_server):
    _, address = start_server(client_ping_min_s=10.0)
    with pytest.raises(grpc.RpcError) as broken:
        _idle_stream(address, 5.0)
    assert broken.value.code() == grpc.StatusCode.UNAVAILABLE
