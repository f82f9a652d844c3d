"""Input edge cases an outside tester found (issue 13), on both backends: each is refused with a code no resend
changes, naming its field, and nothing of it is stored; UNAVAILABLE stays for what a resend can cure."""
from __future__ import annotations

import dataclasses
import time

import grpc
import numpy as np
import pytest
import sqlalchemy as sa

from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from helpers import READER_TOKEN, TOKENS, keyframe_record, make_settings, observation_batch
from ingest.client import AgentClient, channel_for, keyframe_request, static_observation
from urbansg.server import IngestServer
from ingest.servicers import IngestCore
from ingest.writer import IngestWriter
from urbansg.core.config import IngestSettings
from urbansg.v1 import common_pb2, ingest_pb2, ingest_pb2_grpc, transforms_pb2, transforms_pb2_grpc

NOW = time.time()
OK, INVALID, UNAVAILABLE = grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.UNAVAILABLE


def stub(address: str, token: str | None = TOKENS["a1"]):
    return ingest_pb2_grpc.IngestServiceStub(channel_for(address, token))


def observations(batch: int = 0, agent_id: str = "a1", static=None, dynamic=()) -> ingest_pb2.IngestRequest:
    static = [static_observation("tree", 0.5, (1, 2, 0), (1, 1, 3))] if static is None else static
    return ingest_pb2.IngestRequest(observations=ingest_pb2.ObservationBatch(
        agent_id=agent_id, keyframe_seq=1, batch=batch, static_objects=static, dynamic_objects=list(dynamic)))


def car(**fields) -> ingest_pb2.DynamicObservation:
    return ingest_pb2.DynamicObservation(**{"track_instance_id": 3, "camera_id": "cam0", "label": "car", "score": 0.7,
                                            "centroid": common_pb2.Vector3(x=5.0), **fields})


def assert_refused(address: str, request, code: grpc.StatusCode, field: str) -> None:
    """The same answer over Submit and over the stream, where the client does not resend it."""
    with pytest.raises(grpc.RpcError) as info:
        stub(address).Submit(request, timeout=10)
    assert info.value.code() == code, info.value.details()
    assert dict(info.value.trailing_metadata())["urbansg-field"] == field
    with AgentClient(address, "a1", TOKENS["a1"]) as client:
        client.send(request)
        assert client.flush(10)
    assert [(r.code, r.field) for r in client.stats.rejected] == [(code, field)]
    assert client.stats.resent == 0


@pytest.fixture
def served(start_server, empty_store_url):
    """A server on each backend with agent a1 registered and its keyframe 1 stored."""
    srv, address = start_server(empty_store_url)
    stub(address).RegisterAgent(ingest_pb2.RegisterAgentRequest(agent_id="a1"), timeout=10)
    stub(address).Submit(keyframe_request("a1", 1, NOW, np.eye(4), np.ones((20, 4), np.float32)), timeout=10)
    return srv, address


def test_batch_beyond_the_int32_column_is_invalid_argument(served):
    # uint32 on the wire, an int32 column: DuckDB failed the commit (UNAVAILABLE, resent forever) and
    # PostgreSQL stored 2^31 as -2^31
    srv, address = served
    for batch in (2**31, 2**32 - 1):
        assert_refused(address, observations(batch), INVALID, "observations.batch")
    assert stub(address).Submit(observations(2**31 - 1), timeout=10).code == 0  # the largest the column holds
    with srv.store.read() as conn:
        assert conn.execute(sa.text("SELECT batch FROM observation_batches")).scalars().all() == [2**31 - 1]


NUL_CASES = {
    "static label": (observations(static=[static_observation("traffic\x00light", 0.5, (0, 0, 0), (1, 1, 1))]),
                     "observations.static_objects[0].label"),
    "static camera": (observations(static=[static_observation("tree", 0.5, (0, 0, 0), (1, 1, 1), "cam\x00")]),
                      "observations.static_objects[0].camera_id"),
    "dynamic label": (observations(static=[], dynamic=[car(label="c\x00r")]), "observations.dynamic_objects[0].label"),
    "dynamic camera": (observations(static=[], dynamic=[car(camera_id="\x00")]),
                       "observations.dynamic_objects[0].camera_id"),
}


@pytest.mark.parametrize("case", sorted(NUL_CASES))
def test_nul_in_a_string_field_is_invalid_argument(served, case):
    # PostgreSQL text cannot hold NUL (the commit failed: UNAVAILABLE, resent forever); DuckDB stored it
    srv, address = served
    request, field = NUL_CASES[case]
    assert_refused(address, request, INVALID, field)
    assert srv.store.count_rows("observation_batches") == 0 and srv.store.count_rows("observations") == 0


def test_nul_in_the_agent_description_is_invalid_argument(served):
    srv, address = served
    with pytest.raises(grpc.RpcError) as info:  # PostgreSQL answered UNKNOWN (an uncaught DataError)
        stub(address).RegisterAgent(ingest_pb2.RegisterAgentRequest(agent_id="a1", description="lidar\x00cam"),
                                    timeout=10)
    assert info.value.code() == INVALID
    assert dict(info.value.trailing_metadata())["urbansg-field"] == "description"
    assert srv.store.get_agent("a1").description == ""


def test_agent_id_with_a_trailing_newline_is_refused(empty_store_url):
    # "^...$" with re.match accepts "a1\n": in insecure mode that registered a second agent
    upgrade_to_head(empty_store_url)
    settings = make_settings(empty_store_url).model_copy(update={"insecure": True, "tokens": None})
    server = IngestServer(settings, open_store(empty_store_url)).start()
    try:
        address = f"127.0.0.1:{server.port}"
        s = stub(address, None)
        for agent_id in ("a1\n", "a1\r\n", "\na1"):
            with pytest.raises(grpc.RpcError) as info:
                s.RegisterAgent(ingest_pb2.RegisterAgentRequest(agent_id=agent_id), timeout=10)
            assert info.value.code() == INVALID
            assert dict(info.value.trailing_metadata())["urbansg-field"] == "agent_id"
        s.RegisterAgent(ingest_pb2.RegisterAgentRequest(agent_id="a1"), timeout=10)
        for request, field in [(keyframe_request("a1\n", 0, NOW, np.eye(4), np.ones((20, 4), np.float32)),
                                "keyframe.agent_id"), (observations(agent_id="a1\n"), "observations.agent_id")]:
            with pytest.raises(grpc.RpcError) as info:
                s.Submit(request, timeout=10)
            assert info.value.code() == INVALID
            assert dict(info.value.trailing_metadata())["urbansg-field"] == field
        assert [a.agent_id for a in server.store.list_agents()] == ["a1"]
        assert server.store.count_rows("keyframes") == 0
    finally:
        server.stop(grace_s=1.0)


def test_a_record_the_store_refuses_is_invalid_argument_and_spares_its_group(store):
    # records built past validation, so the store itself refuses them: a data error is no reason to resend
    rng = np.random.default_rng(0)
    store.register_agent("a1")
    store.write_ingest([keyframe_record("a1", 0, rng)])
    writer = IngestWriter(store, queue_size=100, batch_max=10)
    core = IngestCore(writer, IngestSettings())
    good = [observation_batch("a1", 0, b) for b in range(3)]
    too_big = observation_batch("a1", 0, 2**31)  # batch is an int32 column
    empty_scan = dataclasses.replace(keyframe_record("a1", 5, rng), n_points=0)  # CHECK (n_points > 0)
    futures = [writer.submit(r) for r in (good[0], too_big, good[1], empty_scan, good[2])]
    writer.start()  # after queueing: the five are committed as one group first
    try:
        answers = [core.finish(f, 20) for f in futures]
    finally:
        writer.stop()
    assert [(a.code, a.field) for a in answers] == [
        (OK, ""), (INVALID, "observations"), (OK, ""), (INVALID, "keyframe"), (OK, "")]
    with store.read() as conn:
        assert conn.execute(sa.text("SELECT batch FROM observation_batches ORDER BY batch")).scalars().all() == [0, 1, 2]
    assert store.keyframe_counts() == {"a1": 1}


def _store_down(*_args, **_kwargs):
    raise sa.exc.OperationalError("INSERT INTO keyframes ...", {}, ConnectionError("server closed the connection"))


@pytest.mark.parametrize("bound", [{"max_attempts": 3, "retry_timeout_s": None},
                                   {"max_attempts": None, "retry_timeout_s": 1.0}], ids=["attempts", "time"])
def test_client_gives_up_on_a_message_answered_unavailable_forever(served, bound):
    srv, address = served
    srv.store.write_ingest = _store_down  # a store failure a resend may cure: the server answers UNAVAILABLE
    with pytest.raises(grpc.RpcError) as info:
        stub(address).Submit(observations(0), timeout=10)
    assert info.value.code() == UNAVAILABLE
    started = time.monotonic()
    with AgentClient(address, "a1", TOKENS["a1"], **bound) as client:
        client.send(observations(1))
        assert client.flush(20), "the client kept resending"
    [rejection] = client.stats.rejected
    assert rejection.code == UNAVAILABLE and rejection.message.startswith("gave up after"), rejection.message
    if bound["max_attempts"]:
        assert client.stats.sent == 3 and rejection.message.startswith("gave up after 3 attempts")
    else:
        assert 1.0 <= time.monotonic() - started < 10
    assert srv.store.count_rows("observation_batches") == 0


def test_store_failures_outside_the_writer_are_unavailable(served):
    # they escaped as UNKNOWN, which tells a client nothing
    srv, address = served
    srv.store.register_agent = _store_down
    srv.store.latest_pose_revision = _store_down
    with pytest.raises(grpc.RpcError) as info:
        stub(address).RegisterAgent(ingest_pb2.RegisterAgentRequest(agent_id="a1"), timeout=10)
    assert info.value.code() == UNAVAILABLE and "retry" in info.value.details()
    transforms = transforms_pb2_grpc.TransformsServiceStub(channel_for(address, READER_TOKEN))
    with pytest.raises(grpc.RpcError) as info:
        transforms.GetLatest(transforms_pb2.GetLatestRequest(), timeout=10)
    assert info.value.code() == UNAVAILABLE


def test_invalid_utf8_in_a_string_field_is_refused_and_the_stream_goes_on(served):
    # protobuf refuses it while parsing (the admission interceptor turns that into a stand-in); the stream
    # handler read request_id of the stand-in, and the stream ended silently, dropping what followed
    srv, address = served
    good = observations(0)
    good.request_id = 7
    bad = good.SerializeToString().replace(b"tree", b"tr\xffe")
    channel = channel_for(address, TOKENS["a1"])
    submit = channel.unary_unary("/urbansg.v1.IngestService/Submit", request_serializer=bytes,
                                 response_deserializer=ingest_pb2.IngestAck.FromString)
    with pytest.raises(grpc.RpcError) as info:
        submit(bad, timeout=10)
    assert info.value.code() == INVALID
    assert dict(info.value.trailing_metadata())["urbansg-field"] == "request"
    stream = channel.stream_stream("/urbansg.v1.IngestService/Stream", request_serializer=bytes,
                                   response_deserializer=ingest_pb2.IngestAck.FromString)
    acks = sorted(stream(iter([bad, good.SerializeToString()]), timeout=10), key=lambda a: a.request_id)
    assert [(a.request_id, a.code, a.field) for a in acks] == [(0, INVALID.value[0], "request"), (7, 0, "")]
    assert srv.store.count_rows("observation_batches") == 1
