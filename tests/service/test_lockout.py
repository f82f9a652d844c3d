"""No client can lock agents out (issue 13): hundreds of idle streams of every kind, and an agent keeps ingesting.

Before ingest.admission, one gRPC limit (64) was shared by every call and health/reflection needed no token:
64 idle reflection streams, or 64 Subscribe streams on one agent's token, made every Submit RESOURCE_EXHAUSTED.
"""
from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from helpers import READER_TOKEN, TOKENS
from ingest.client import AgentClient, channel_for
from urbansg.v1 import ingest_pb2, ingest_pb2_grpc, query_pb2, query_pb2_grpc, transforms_pb2, transforms_pb2_grpc

IDLE_STREAMS_PER_KIND = 500


def _silent(stop: threading.Event):
    stop.wait(120)
    yield from ()


def _open_idle_streams(address: str, stop: threading.Event) -> list:
    """IDLE_STREAMS_PER_KIND streams of each long-lived kind, nothing sent or read on any of them."""
    open_channel = grpc.insecure_channel(address)
    agent_channel = channel_for(address, TOKENS["a2"])  # one principal's subscriptions
    reader_channel = channel_for(address, READER_TOKEN)
    reflection = reflection_pb2_grpc.ServerReflectionStub(open_channel)
    health = health_pb2_grpc.HealthStub(open_channel)
    transforms = transforms_pb2_grpc.TransformsServiceStub(agent_channel)
    events = query_pb2_grpc.QueryServiceStub(reader_channel)
    calls = []
    for _ in range(IDLE_STREAMS_PER_KIND):
        calls.append(reflection.ServerReflectionInfo(_silent(stop), timeout=120))
        calls.append(health.Watch(health_pb2.HealthCheckRequest(), timeout=120))
        calls.append(transforms.Subscribe(transforms_pb2.SubscribeTransformsRequest(), timeout=120))
        calls.append(events.SubscribeEvents(query_pb2.SubscribeEventsRequest(), timeout=120))
    return calls


def _refused(calls) -> int:
    refused = 0
    for call in calls:
        if call.done() and call.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
            refused += 1
    return refused


@pytest.mark.slow
def test_an_agent_keeps_ingesting_next_to_hundreds_of_idle_streams_of_every_kind(start_server):
    srv, address = start_server()
    stop = threading.Event()
    calls = _open_idle_streams(address, stop)
    try:
        deadline = time.monotonic() + 60
        expected_admitted = 8 + 4 + 4  # unauthenticated streams (health watch + reflection), 4 per token for the rest
        while time.monotonic() < deadline and _refused(calls) < len(calls) - expected_admitted - 8:
            time.sleep(0.5)
        assert _refused(calls) >= len(calls) - expected_admitted - 8, "the extra streams were not refused"
        started = time.monotonic()
        with AgentClient(address, "a1", TOKENS["a1"]) as client:
            client.register("next to idle streams")
            for seq in range(20):
                client.send_keyframe(seq, time.time(), np.eye(4), np.random.default_rng(seq).normal(
                    0, 10, (500, 4)).astype(np.float32))
            assert client.flush(60)
            assert (client.stats.acked, len(client.stats.rejected)) == (20, 0)
        assert srv.store.keyframe_counts() == {"a1": 20}
        assert time.monotonic() - started < 30
        health = health_pb2_grpc.HealthStub(grpc.insecure_channel(address))
        assert health.Check(health_pb2.HealthCheckRequest(), timeout=5).status == health_pb2.HealthCheckResponse.SERVING
    finally:
        stop.set()
        for call in calls:
            call.cancel()


def test_one_tokens_subscriptions_are_capped_and_do_not_block_another_token(start_server):
    _, address = start_server(max_subscriptions_per_caller=2)
    transforms = transforms_pb2_grpc.TransformsServiceStub(channel_for(address, TOKENS["a2"]))
    held = [transforms.Subscribe(transforms_pb2.SubscribeTransformsRequest(), timeout=30) for _ in range(2)]
    time.sleep(0.5)
    extra = transforms.Subscribe(transforms_pb2.SubscribeTransformsRequest(), timeout=30)
    with pytest.raises(grpc.RpcError) as info:
        next(extra)
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    other = transforms_pb2_grpc.TransformsServiceStub(channel_for(address, TOKENS["a1"]))
    mine = other.Subscribe(transforms_pb2.SubscribeTransformsRequest(), timeout=30)
    time.sleep(0.5)
    assert not mine.done()  # admitted: a1 has slots of its own
    for call in (*held, mine):
        call.cancel()


def test_an_idle_reflection_stream_is_closed(start_server):
    _, address = start_server(open_stream_idle_s=0.5)
    stop = threading.Event()
    call = reflection_pb2_grpc.ServerReflectionStub(grpc.insecure_channel(address)).ServerReflectionInfo(
        _silent(stop), timeout=30)
    started = time.monotonic()
    with pytest.raises(grpc.RpcError) as info:
        next(call)
    assert info.value.code() == grpc.StatusCode.CANCELLED
    assert time.monotonic() - started < 10
    stop.set()


def test_a_health_watch_is_closed_after_its_lifetime(start_server):
    _, address = start_server(open_stream_max_s=0.5)
    call = health_pb2_grpc.HealthStub(grpc.insecure_channel(address)).Watch(health_pb2.HealthCheckRequest(), timeout=30)
    assert next(call).status == health_pb2.HealthCheckResponse.SERVING
    started = time.monotonic()
    with pytest.raises(grpc.RpcError) as info:
        next(call)
    assert info.value.code() == grpc.StatusCode.CANCELLED
    assert time.monotonic() - started < 10


def test_unauthenticated_calls_take_no_slot(start_server):
    """Calls without a valid token are refused before admission: they cannot use up ingest's slots."""
    _, address = start_server(max_ingest_calls=1)
    stop = threading.Event()
    calls = []
    for token in (None, "not-a-token"):
        anonymous = ingest_pb2_grpc.IngestServiceStub(channel_for(address, token))
        calls += [anonymous.Stream(_silent(stop), timeout=30) for _ in range(20)]
    try:
        for call in calls:
            with pytest.raises(grpc.RpcError) as info:
                next(call)
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        registered = ingest_pb2_grpc.IngestServiceStub(channel_for(address, TOKENS["a1"])).RegisterAgent(
            ingest_pb2.RegisterAgentRequest(agent_id="a1"), timeout=5)
        assert registered.agent_id == "a1"  # the one ingest slot is still free
    finally:
        stop.set()


def test_an_unparsable_message_is_invalid_argument_on_every_unary_call(start_server):
    _, address = start_server()
    channel = channel_for(address, TOKENS["a1"])
    for method in ("/urbansg.v1.IngestService/Submit", "/urbansg.v1.IngestService/RegisterAgent",
                   "/urbansg.v1.TransformsService/GetLatest"):
        call = channel.unary_unary(method, request_serializer=lambda b: b, response_deserializer=lambda b: b)
        with pytest.raises(grpc.RpcError) as info:
            call(b"\xff\xff\xff\xff", timeout=5)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, method
        assert ("urbansg-field", "request") in tuple(info.value.trailing_metadata())
