"""`urbansg serve` hosts the SLAM worker: keyframes streamed in come back as pose-graph revisions."""
from __future__ import annotations

import time

import numpy as np
import pytest

from helpers import READER_TOKEN, TOKENS
from ingest.client import AgentClient, channel_for
from urbansg.demo import synthetic_keyframe
from urbansg.v1 import transforms_pb2, transforms_pb2_grpc


@pytest.mark.parametrize("backend", ["duckdb", "postgresql"])
def test_streamed_keyframes_are_published_as_revisions(start_server, backend, request):
    db_url = request.getfixturevalue("pg_url") if backend == "postgresql" else None
    srv, address = start_server(db_url, slam=True)
    assert all(w.alive for w in srv.workers)
    rng = np.random.default_rng(0)
    with AgentClient(address, "a1", TOKENS["a1"]) as client:
        client.register()
        for seq in range(4):
            T = np.eye(4)
            T[0, 3] = 2.0 * seq  # drives 2 m forward per keyframe past the same street
            client.send_keyframe(seq, time.time(), T, synthetic_keyframe(rng, 8000))
        assert client.flush(30)
    transforms = transforms_pb2_grpc.TransformsServiceStub(channel_for(address, READER_TOKEN))
    published: set[int] = set()
    deadline = time.monotonic() + 90
    stream = transforms.Subscribe(transforms_pb2.SubscribeTransformsRequest(agent_ids=["a1"]), timeout=90)
    for revision in stream:
        published |= {k.seq for k in revision.keyframes}
        if published >= {0, 1, 2, 3} or time.monotonic() > deadline:
            break
    stream.cancel()
    assert published >= {0, 1, 2, 3}
    latest = srv.store.latest_pose_revision(["a1"])
    T_world_odom = latest.agents[0].T_world_odom
    np.testing.assert_allclose(T_world_odom, np.eye(4), atol=1e-6)  # the first agent's frame is the world frame
