"""Issue 17, item 6 (part): a refusal that names a field names it twice, in the trailing metadata clients read since
v1 (``urbansg-field``) and as a google.rpc.BadRequest field violation (read here with grpcio-status's own parser)."""
from __future__ import annotations

import time

import grpc
import numpy as np
import pytest
from grpc_status import rpc_status

from api.client import QueryClient, field_of
from google.rpc import error_details_pb2
from helpers import READER_TOKEN, TOKENS
from ingest.client import channel_for, keyframe_request
from ingest.status import field_violations
from urbansg.core.results import NodeQuery
from urbansg.v1 import ingest_pb2, ingest_pb2_grpc


def _bad_request(error: grpc.RpcError) -> error_details_pb2.BadRequest:
    status = rpc_status.from_call(error)  # grpcio-status checks code and message against the call's
    assert status is not None and status.code == error.code().value[0] and status.message == error.details()
    (detail,) = status.details
    request = error_details_pb2.BadRequest()
    assert detail.Unpack(request)
    return request


def test_a_bad_query_filter_is_a_field_violation(server):
    _, address = server
    with QueryClient(address, READER_TOKEN) as client, pytest.raises(grpc.RpcError) as refused:
        client.find_nodes(NodeQuery(near=(0.0, 0.0), radius=-5.0))
    violation, = _bad_request(refused.value).field_violations
    assert (violation.field, field_of(refused.value)) == ("radius", "radius")
    assert "must be > 0" in violation.description
    assert field_violations(refused.value) == [("radius", violation.description)]


def test_a_bad_ingest_message_is_a_field_violation(server):
    _, address = server
    stub = ingest_pb2_grpc.IngestServiceStub(channel_for(address, TOKENS["a1"]))
    stub.RegisterAgent(ingest_pb2.RegisterAgentRequest(agent_id="a1"), timeout=10)
    with pytest.raises(grpc.RpcError) as refused:
        stub.Submit(keyframe_request("a1", 0, 1.0, np.eye(4), np.zeros((4, 4), np.float32)), timeout=10)
    assert refused.value.code() == grpc.StatusCode.OUT_OF_RANGE
    assert [v.field for v in _bad_request(refused.value).field_violations] == ["keyframe.stamp"]


def test_a_refusal_without_a_field_has_no_details(server):
    _, address = server
    with QueryClient(address, TOKENS["a1"]) as client, pytest.raises(grpc.RpcError) as refused:
        client.find_nodes(NodeQuery(limit=1))  # a write token asking a query: no field to blame
    assert refused.value.code() == grpc.StatusCode.PERMISSION_DENIED
    assert field_violations(refused.value) == [] and rpc_status.from_call(refused.value) is None
    stub = ingest_pb2_grpc.IngestServiceStub(channel_for(address, TOKENS["a1"]))
    with pytest.raises(grpc.RpcError) as wrong_agent:  # agent a1's token writing as a2: the agent id is to blame
        stub.Submit(keyframe_request("a2", 0, time.time(), np.eye(4), np.zeros((4, 4), np.float32)), timeout=10)
    assert [f for f, _ in field_violations(wrong_agent.value)] == ["keyframe.agent_id"]
