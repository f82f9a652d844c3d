"""Service-level tests: the real server over real gRPC on loopback, with real clients."""
from __future__ import annotations

import threading

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from helpers import READER_TOKEN, TOKENS
from graph_store import open_store
from ingest.client import AgentClient, channel_for, keyframe_request, static_observation
from urbansg.v1 import common_pb2, ingest_pb2, ingest_pb2_grpc, transforms_pb2, transforms_pb2_grpc

NOW = __import__("time").time()


def scan(n: int = 200, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 10, (n, 4)).astype(np.float32)


def pose(x: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def stub(address: str, token: str | None = TOKENS["a1"]):
    return ingest_pb2_grpc.IngestServiceStub(channel_for(address, token))


def register(address: str, agent: str = "a1"):
    return stub(address, TOKENS[agent]).RegisterAgent(ingest_pb2.RegisterAgentRequest(agent_id=agent), timeout=5)


def test_three_agents_stream_concurrently(server):
    srv, address = server
    counts = {}

    def drive(agent: str) -> None:
        with AgentClient(address, agent, TOKENS[agent]) as client:
            client.register("test vehicle")
            for seq in range(40):
                client.send_keyframe(seq, NOW + seq, pose(seq), scan(500, seq))
                client.send_observations(seq, 0, static=[static_observation("traffic light", 0.9, (1, 2, 3), (.3, .3, 1))])
            assert client.flush(60)
            counts[agent] = (client.stats.acked, len(client.stats.rejected))

    threads = [threading.Thread(target=drive, args=(a,)) for a in TOKENS]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert counts == {a: (80, 0) for a in TOKENS}
    assert srv.store.keyframe_counts() == {a: 40 for a in TOKENS}
    assert srv.store.count_rows("observations") == 120
    kf = srv.store.get_keyframe("a2", 7)
    np.testing.assert_array_equal(kf.points(), scan(500, 7))
    np.testing.assert_allclose(kf.T_odom_keyframe, pose(7))


def test_health_and_reflection_need_no_token(server):
    _, address = server
    channel = grpc.insecure_channel(address)
    health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service="urbansg.v1.IngestService"))
    assert health.status == health_pb2.HealthCheckResponse.SERVING
    responses = reflection_pb2_grpc.ServerReflectionStub(channel).ServerReflectionInfo(
        iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
    names = {s.name for s in next(responses).list_services_response.service}
    assert {"urbansg.v1.IngestService", "urbansg.v1.TransformsService"} <= names


def _bad_keyframes():
    good = keyframe_request("a1", 1, NOW, pose(), scan())
    cases = {}

    def case(name, code, field, mutate):
        request = ingest_pb2.IngestRequest()
        request.CopyFrom(good)
        mutate(request)
        cases[name] = (request, code, field)

    INVALID, EXHAUSTED = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED
    case("nan pose", INVALID, "keyframe.T_odom_keyframe.matrix.m", lambda r: r.keyframe.T_odom_keyframe.matrix.m.__setitem__(3, float("nan")))
    case("sheared rotation", INVALID, "keyframe.T_odom_keyframe.matrix.m", lambda r: r.keyframe.T_odom_keyframe.matrix.m.__setitem__(1, 0.3))
    case("reflection", INVALID, "keyframe.T_odom_keyframe.matrix.m", lambda r: r.keyframe.T_odom_keyframe.matrix.m.__setitem__(0, -1.0))
    case("bad last row", INVALID, "keyframe.T_odom_keyframe.matrix.m", lambda r: r.keyframe.T_odom_keyframe.matrix.m.__setitem__(12, 1.0))
    case("15 values", INVALID, "keyframe.T_odom_keyframe.matrix.m", lambda r: r.keyframe.T_odom_keyframe.matrix.m.pop())
    case("non-unit quaternion", INVALID, "keyframe.T_odom_keyframe.translation_rotation.rotation",
         lambda r: r.keyframe.T_odom_keyframe.CopyFrom(common_pb2.Transform(translation_rotation=common_pb2.TranslationRotation(
             rotation=common_pb2.Quaternion(w=0.9, x=0.1)))))
    case("no pose", INVALID, "keyframe.T_odom_keyframe", lambda r: r.keyframe.ClearField("T_odom_keyframe"))
    case("count mismatch", INVALID, "keyframe.scan.xyzi", lambda r: setattr(r.keyframe.scan, "point_count", 199))
    case("empty scan", INVALID, "keyframe.scan.point_count",
         lambda r: r.keyframe.scan.CopyFrom(common_pb2.PointCloud(point_count=0)))
    case("all-nan scan", INVALID, "keyframe.scan.xyzi",
         lambda r: setattr(r.keyframe.scan, "xyzi", np.full((200, 4), np.nan, np.float32).tobytes()))
    case("some inf points", INVALID, "keyframe.scan.xyzi",
         lambda r: setattr(r.keyframe.scan, "xyzi", np.vstack([scan(199), [[np.inf, 0, 0, 0]]]).astype(np.float32).tobytes()))
    case("bad labels", INVALID, "keyframe.scan.labels", lambda r: setattr(r.keyframe.scan, "labels", b"\x00" * 7))
    case("too many points", EXHAUSTED, "keyframe.scan.point_count",
         lambda r: r.keyframe.scan.CopyFrom(common_pb2.PointCloud(point_count=3000, xyzi=scan(3000).tobytes())))
    case("nan stamp", INVALID, "keyframe.stamp", lambda r: setattr(r.keyframe, "stamp", float("nan")))
    case("future stamp", grpc.StatusCode.OUT_OF_RANGE, "keyframe.stamp", lambda r: setattr(r.keyframe, "stamp", NOW + 86400))
    case("bad agent id", INVALID, "keyframe.agent_id", lambda r: setattr(r.keyframe, "agent_id", "a 1/../"))
    case("no payload", INVALID, "payload", lambda r: r.ClearField("keyframe"))
    return cases


BAD_KEYFRAMES = _bad_keyframes()


@pytest.mark.parametrize("name", sorted(BAD_KEYFRAMES))
def test_bad_keyframes_get_exact_codes_and_store_nothing(start_server, name):
    srv, address = start_server(max_points=2000)
    register(address)
    request, code, field = BAD_KEYFRAMES[name]
    with pytest.raises(grpc.RpcError) as info:
        stub(address).Submit(request, timeout=5)
    assert info.value.code() == code, info.value.details()
    assert dict(info.value.trailing_metadata())["urbansg-field"] == field
    with AgentClient(address, "a1", TOKENS["a1"]) as client:  # the same case over the stream: same code
        client.send(request)
        assert client.flush(10)
    assert [(r.code, r.field) for r in client.stats.rejected] == [(code, field)]
    assert srv.store.count_rows("keyframes") == 0


def test_bad_observations_and_ordering_rules(server):
    srv, address = server
    register(address)
    s = stub(address)
    orphan = ingest_pb2.IngestRequest(observations=ingest_pb2.ObservationBatch(agent_id="a1", keyframe_seq=5))
    with pytest.raises(grpc.RpcError) as info:
        s.Submit(orphan, timeout=5)
    assert info.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    s.Submit(keyframe_request("a1", 5, NOW, pose(), scan()), timeout=5)
    bad_score = ingest_pb2.IngestRequest()
    bad_score.CopyFrom(orphan)
    bad_score.observations.static_objects.append(static_observation("tree", 2.0, (0, 0, 0), (1, 1, 1)))
    no_box = ingest_pb2.IngestRequest()
    no_box.CopyFrom(orphan)
    no_box.observations.static_objects.append(ingest_pb2.StaticObservation(label="tree", score=0.5))
    flat_box = ingest_pb2.IngestRequest()
    flat_box.CopyFrom(orphan)
    flat_box.observations.static_objects.append(static_observation("tree", 0.5, (0, 0, 0), (1, 0, 1)))
    no_centroid = ingest_pb2.IngestRequest()
    no_centroid.CopyFrom(orphan)
    no_centroid.observations.dynamic_objects.append(ingest_pb2.DynamicObservation(label="car", score=0.5))
    for request, field in [(bad_score, "observations.static_objects[0].score"),
                           (no_box, "observations.static_objects[0].box"),
                           (flat_box, "observations.static_objects[0].box.size"),
                           (no_centroid, "observations.dynamic_objects[0].centroid")]:
        with pytest.raises(grpc.RpcError) as info:
            s.Submit(request, timeout=5)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert dict(info.value.trailing_metadata())["urbansg-field"] == field
    assert srv.store.count_rows("observations") == 0
    s.Submit(orphan, timeout=5)  # now the keyframe exists: an empty batch is fine
    assert srv.store.count_rows("observation_batches") == 1


def test_unregistered_agent_is_refused(server):
    srv, address = server
    with pytest.raises(grpc.RpcError) as info:
        stub(address).Submit(keyframe_request("a1", 0, NOW, pose(), scan()), timeout=5)
    assert info.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "RegisterAgent" in info.value.details()


def test_duplicate_and_conflicting_resends(server):
    srv, address = server
    register(address)
    s = stub(address)
    first = keyframe_request("a1", 3, NOW, pose(), scan(seed=1))
    assert s.Submit(first, timeout=5).duplicate is False
    again = s.Submit(first, timeout=5)
    assert again.code == 0 and again.duplicate is True
    with pytest.raises(grpc.RpcError) as info:
        s.Submit(keyframe_request("a1", 3, NOW, pose(), scan(seed=2)), timeout=5)
    assert info.value.code() == grpc.StatusCode.ALREADY_EXISTS
    assert srv.store.keyframe_counts() == {"a1": 1}
    np.testing.assert_array_equal(srv.store.get_keyframe("a1", 3).points(), scan(seed=1))
    assert register(address).last_keyframe_seq == 3


CALLS = {
    "RegisterAgent": lambda ch: ingest_pb2_grpc.IngestServiceStub(ch).RegisterAgent(
        ingest_pb2.RegisterAgentRequest(agent_id="a1"), timeout=5),
    "Submit": lambda ch: ingest_pb2_grpc.IngestServiceStub(ch).Submit(
        keyframe_request("a1", 0, NOW, pose(), scan()), timeout=5),
    "Stream": lambda ch: list(ingest_pb2_grpc.IngestServiceStub(ch).Stream(
        iter([keyframe_request("a1", 0, NOW, pose(), scan())]), timeout=5)),
    "Subscribe": lambda ch: next(transforms_pb2_grpc.TransformsServiceStub(ch).Subscribe(
        transforms_pb2.SubscribeTransformsRequest(), timeout=5)),
    "GetLatest": lambda ch: transforms_pb2_grpc.TransformsServiceStub(ch).GetLatest(
        transforms_pb2.GetLatestRequest(), timeout=5),
}


@pytest.mark.parametrize("method", sorted(CALLS))
@pytest.mark.parametrize("token", [None, "wrong-token"])
def test_every_rpc_needs_a_known_token(server, method, token):
    _, address = server
    with pytest.raises(grpc.RpcError) as info:
        CALLS[method](channel_for(address, token))
    assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED


@pytest.mark.parametrize("token", [TOKENS["a2"], READER_TOKEN])
@pytest.mark.parametrize("method", ["RegisterAgent", "Submit"])
def test_writing_as_another_agent_is_denied(server, method, token):
    srv, address = server
    register(address)
    with pytest.raises(grpc.RpcError) as info:
        CALLS[method](channel_for(address, token))
    assert info.value.code() == grpc.StatusCode.PERMISSION_DENIED
    assert srv.store.count_rows("keyframes") == 0


def test_transforms_are_streamed_to_subscribers(server):
    from urbansg.core.records import AgentTransformRecord, KeyframePoseRecord

    srv, address = server
    register(address)
    stub(address).Submit(keyframe_request("a1", 0, NOW, pose(), scan()), timeout=5)
    transforms = transforms_pb2_grpc.TransformsServiceStub(channel_for(address, READER_TOKEN))
    with pytest.raises(grpc.RpcError) as info:
        transforms.GetLatest(transforms_pb2.GetLatestRequest(), timeout=5)
    assert info.value.code() == grpc.StatusCode.NOT_FOUND
    stream = transforms.Subscribe(transforms_pb2.SubscribeTransformsRequest(), timeout=10)
    T = pose(500.0)
    rev = srv.store.write_pose_revision("loop_closure", [AgentTransformRecord("a1", "m1", T)],
                                       [KeyframePoseRecord("a1", 0, T)])
    got = next(stream)
    assert got.revision == rev and got.agents[0].agent_id == "a1"
    assert list(got.agents[0].T_world_odom.matrix.m) == T.ravel().tolist()
    stream.cancel()
    assert transforms.GetLatest(transforms_pb2.GetLatestRequest(), timeout=5).revision == rev


def test_ingest_overload_gets_resource_exhausted_quickly_and_subscriptions_never_take_its_slots(start_server):
    import time

    _, address = start_server(max_ingest_calls=1)
    transforms = transforms_pb2_grpc.TransformsServiceStub(channel_for(address, READER_TOKEN))
    subscription = transforms.Subscribe(transforms_pb2.SubscribeTransformsRequest(), timeout=30)
    time.sleep(0.3)
    register(address)  # a subscription holds no ingest slot (gRPC's one shared limit let it lock agents out)
    quiet = threading.Event()

    def silent():  # an idle ingest stream: it holds the only ingest slot
        quiet.wait(30)
        yield from ()

    held = stub(address).Stream(silent(), timeout=30)
    time.sleep(0.5)
    started = time.monotonic()
    with pytest.raises(grpc.RpcError) as info:
        register(address)
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert time.monotonic() - started < 2.0
    quiet.set()
    held.cancel()
    subscription.cancel()


def test_oversize_message_is_resource_exhausted(start_server):
    srv, address = start_server(max_message_bytes=64 * 1024)
    register(address)
    with pytest.raises(grpc.RpcError) as info:
        stub(address).Submit(keyframe_request("a1", 0, NOW, pose(), scan(8000)), timeout=5)
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert srv.store.count_rows("keyframes") == 0


def test_tls_with_tokens(tmp_path):
    import subprocess
    import time

    from graph_store.migrate import upgrade_to_head
    from helpers import make_settings
    from urbansg.server import IngestServer

    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost"],
                   check=True, capture_output=True)
    url = f"duckdb:///{tmp_path / 'tls.duckdb'}"
    upgrade_to_head(url)
    settings = make_settings(url).model_copy(update={"listen": "localhost:0", "tls_cert": cert, "tls_key": key})
    server = IngestServer(settings, open_store(url)).start()
    try:
        address = f"localhost:{server.port}"
        with AgentClient(address, "a1", TOKENS["a1"], root_certificates=cert.read_bytes()) as client:
            client.register()
            client.send_keyframe(0, NOW, pose(), scan())
            assert client.flush(20) and client.stats.acked == 1
        with pytest.raises(grpc.RpcError) as info:  # a plaintext client cannot talk to the TLS port
            stub(address).RegisterAgent(ingest_pb2.RegisterAgentRequest(agent_id="a1"), timeout=3)
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE
        other_key, other_cert = tmp_path / "other-key.pem", tmp_path / "other-cert.pem"
        subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(other_key), "-out",
                        str(other_cert), "-days", "1", "-subj", "/CN=localhost"], check=True, capture_output=True)
        started = time.monotonic()  # the wrong root certificate is reported at once, not after the deadline
        with AgentClient(address, "a1", TOKENS["a1"], root_certificates=other_cert.read_bytes()) as client:
            with pytest.raises(grpc.RpcError, match="CERTIFICATE_VERIFY_FAILED"):
                client.register(timeout=30)
        assert time.monotonic() - started < 10
    finally:
        server.stop(grace_s=1.0)
    with open_store(url) as store:
        assert store.keyframe_counts() == {"a1": 1}
