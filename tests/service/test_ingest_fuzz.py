"""Fuzzed ingest requests: whatever the content, the answer is a deliberate status, never UNKNOWN/INTERNAL."""
from __future__ import annotations

import grpc
import numpy as np
from hypothesis import HealthCheck, given, settings, strategies as st

from helpers import TOKENS
from ingest.client import channel_for
from urbansg.v1 import common_pb2, ingest_pb2, ingest_pb2_grpc

DELIBERATE = {grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED,
              grpc.StatusCode.OUT_OF_RANGE, grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.ALREADY_EXISTS,
              grpc.StatusCode.PERMISSION_DENIED}
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


def _float32_bytes(values) -> bytes:
    with np.errstate(over="ignore", invalid="ignore"):  # huge doubles become inf: that is part of the fuzz
        return np.asarray(values, dtype=np.float64).astype("<f4").tobytes()


@st.composite
def keyframes(draw):
    n = draw(st.integers(0, 40))
    raw = draw(st.one_of(st.binary(max_size=16 * 41),
                         st.lists(floats, min_size=4 * n, max_size=4 * n).map(
                             _float32_bytes)))
    matrix = draw(st.lists(floats, min_size=0, max_size=17))
    transform = draw(st.sampled_from(["matrix", "tq", "none"]))
    kf = ingest_pb2.Keyframe(agent_id=draw(st.sampled_from(["a1", "a2", "", "a1" * 40])),
                             seq=draw(st.integers(0, 2**64 - 1)), stamp=draw(floats),
                             scan=common_pb2.PointCloud(point_count=draw(st.sampled_from([n, n + 1, 0, 2**32 - 1])),
                                                        xyzi=raw, labels=draw(st.binary(max_size=8))))
    if transform == "matrix":
        kf.T_odom_keyframe.matrix.m.extend(matrix)
    elif transform == "tq":
        kf.T_odom_keyframe.translation_rotation.rotation.CopyFrom(
            common_pb2.Quaternion(w=draw(floats), x=draw(floats), y=draw(floats), z=draw(floats)))
    return ingest_pb2.IngestRequest(keyframe=kf)


@st.composite
def observation_batches(draw):
    static = [ingest_pb2.StaticObservation(
        label=draw(st.text(max_size=5)), score=draw(st.floats(width=32, allow_nan=True)),
        box=common_pb2.Box3D(center=common_pb2.Vector3(x=draw(floats)), size=common_pb2.Vector3(
            x=draw(floats), y=draw(floats), z=draw(floats))))
        for _ in range(draw(st.integers(0, 3)))]
    dynamic = [ingest_pb2.DynamicObservation(label=draw(st.text(max_size=5)), track_instance_id=draw(st.integers(0, 2**64 - 1)),
                                             centroid=common_pb2.Vector3(x=draw(floats)), stamp=draw(floats))
               for _ in range(draw(st.integers(0, 2)))]
    return ingest_pb2.IngestRequest(observations=ingest_pb2.ObservationBatch(
        agent_id="a1", keyframe_seq=draw(st.integers(0, 3)), batch=draw(st.integers(0, 2)),
        static_objects=static, dynamic_objects=dynamic))


def test_fuzzed_requests_get_deliberate_statuses(server):
    srv, address = server
    stub = ingest_pb2_grpc.IngestServiceStub(channel_for(address, TOKENS["a1"]))
    stub.RegisterAgent(ingest_pb2.RegisterAgentRequest(agent_id="a1"), timeout=5)
    seen = set()

    @settings(max_examples=80, deadline=None, suppress_health_check=list(HealthCheck))
    @given(request=st.one_of(keyframes(), observation_batches()))
    def check(request):
        try:
            stub.Submit(request, timeout=5)
            code = grpc.StatusCode.OK
        except grpc.RpcError as error:
            code = error.code()
        seen.add(code)
        assert code in DELIBERATE, (code, request)

    check()
    assert grpc.StatusCode.INVALID_ARGUMENT in seen
