"""The client library agents use: register, then stream with a bounded send queue and acks.

Every message stays "unacknowledged" until the server acks it. When the stream breaks, the
client reconnects with backoff and resends every unacknowledged message in order; that is safe
because ingest is idempotent on (agent, seq) and (agent, keyframe_seq, batch). Resending is bounded:
a message sent ``max_attempts`` times, or still answered with a retryable code ``retry_timeout_s`` after
its first send, is given up and reported in ``stats.rejected`` like a refusal.
"""
from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import grpc
import numpy as np

from ingest.wire import point_cloud_message, transform_message
from urbansg.v1 import common_pb2, ingest_pb2, ingest_pb2_grpc

log = logging.getLogger(__name__)

# Codes after which resending the same message cannot succeed. Every other code is retried (with a pause
# that grows per message) unless the ack names a field: the server then refused the content itself.
FINAL_CODES = {grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.ALREADY_EXISTS, grpc.StatusCode.PERMISSION_DENIED,
               grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.OUT_OF_RANGE, grpc.StatusCode.UNAUTHENTICATED}
CODE_BY_NUMBER = {code.value[0]: code for code in grpc.StatusCode}
RpcError = grpc.RpcError  # for callers outside the wire layer that report refusals


@dataclass(frozen=True)
class Rejection:
    request_id: int
    code: grpc.StatusCode
    message: str
    field: str


@dataclass
class ClientStats:
    sent: int = 0
    acked: int = 0
    duplicates: int = 0
    resent: int = 0
    reconnects: int = 0
    failovers: int = 0  # switches to another server address
    rejected: list[Rejection] = field(default_factory=list)
    ack_latencies_s: list[float] = field(default_factory=list)


TLS_FAILURE_MARKS = ("Tls handshake failed", "CERTIFICATE_VERIFY_FAILED", "SSL_ERROR")


def is_tls_failure(error: grpc.RpcError) -> bool:
    """A connection refused by TLS (wrong or missing root certificate, wrong name): no wait cures it."""
    return any(mark in (error.details() or "") for mark in TLS_FAILURE_MARKS)


KEEPALIVE_S = 30.0  # a vehicle's connection pings this often, so a dead link is noticed (the server allows >= 10 s)


def channel_for(address: str, token: str | None, root_certificates: bytes | None = None,
                keepalive_s: float = KEEPALIVE_S) -> grpc.Channel:
    """A channel that sends the bearer token on every call; TLS when ``root_certificates`` (PEM) is given. It
    pings the server every ``keepalive_s``, also between calls (a stream silent for minutes stays known alive)."""
    options = [("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20),
               ("grpc.keepalive_time_ms", int(keepalive_s * 1000)), ("grpc.keepalive_timeout_ms", 10_000),
               ("grpc.keepalive_permit_without_calls", 1), ("grpc.http2.max_pings_without_data", 0)]
    if root_certificates is None:
        channel = grpc.insecure_channel(address, options=options)
    else:
        channel = grpc.secure_channel(address, grpc.ssl_channel_credentials(root_certificates), options=options)
    if token:
        return grpc.intercept_channel(channel, _BearerToken(token))
    return channel


class _BearerToken(grpc.UnaryUnaryClientInterceptor, grpc.StreamStreamClientInterceptor,
                   grpc.UnaryStreamClientInterceptor, grpc.StreamUnaryClientInterceptor):
    def __init__(self, token: str):
        self._metadata = (("authorization", f"Bearer {token}"),)

    def _details(self, details):
        return details._replace(metadata=tuple(details.metadata or ()) + self._metadata)

    def intercept_unary_unary(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_unary_stream(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_stream_unary(self, continuation, details, request_iterator):
        return continuation(self._details(details), request_iterator)

    def intercept_stream_stream(self, continuation, details, request_iterator):
        return continuation(self._details(details), request_iterator)


def keyframe_request(agent_id: str, seq: int, stamp: float, T_odom_keyframe: np.ndarray, points: np.ndarray,
                     labels: np.ndarray | None = None) -> ingest_pb2.IngestRequest:
    return ingest_pb2.IngestRequest(keyframe=ingest_pb2.Keyframe(
        agent_id=agent_id, seq=seq, stamp=stamp, T_odom_keyframe=transform_message(T_odom_keyframe),
        scan=point_cloud_message(points, labels)))


class AgentClient:
    """One agent's connection. Use ``with AgentClient(...) as client:``; ``flush()`` waits for all acks.

    ``max_attempts`` bounds how often one message is sent (its first send, resends after a retryable answer
    such as UNAVAILABLE, and resends after a reconnect); ``retry_timeout_s`` bounds how long after its first
    send a message the server keeps answering with a retryable code is resent. A message past either bound
    is given up: it appears in ``stats.rejected`` with the last code and a message starting "gave up".
    None lifts a bound. A server that is unreachable costs no attempts (the stream waits for it).

    ``address``: one server, or several ingest replicas of one store ("host:port,host:port" or a sequence). With
    several, a broken or unreachable stream fails over to the next address and resends what was not acknowledged
    there (the store's keys make a message acknowledged twice a duplicate, not a second copy); ``stats.failovers``
    counts the switches, ``address`` is the one in use.
    """

    def __init__(self, address: str | Sequence[str], agent_id: str, token: str | None = None, *, send_queue_size: int = 256,
                 max_in_flight: int = 128, reconnect_backoff_s: float = 0.2, max_backoff_s: float = 5.0,
                 root_certificates: bytes | None = None, max_attempts: int | None = 20,
                 retry_timeout_s: float | None = 120.0):
        self.addresses = tuple(a.strip() for a in (address.split(",") if isinstance(address, str) else address)
                               if a.strip())
        if not self.addresses:
            raise ValueError("no server address given")
        self.address = self.addresses[0]
        self.agent_id = agent_id
        self.token = token
        self.stats = ClientStats()
        self._send_queue: queue.Queue = queue.Queue(maxsize=send_queue_size)
        self._in_flight = threading.BoundedSemaphore(max_in_flight)
        self._unacked: OrderedDict[int, tuple[ingest_pb2.IngestRequest, float]] = OrderedDict()
        self._lock = threading.Condition()
        self._ids = itertools.count(1)
        self._closing = threading.Event()
        self._backoff = (reconnect_backoff_s, max_backoff_s)
        self._max_attempts = max_attempts
        self._retry_timeout_s = retry_timeout_s
        self._attempts: dict[int, tuple[int, float]] = {}  # request id -> (sends so far, first send, monotonic)
        self._retrying = 0  # messages pausing before they are queued again
        # A broken stream's request generator can dequeue one more message after the next stream took its resend
        # snapshot; it hands such a message to the live stream here instead of to the dead call (that lost it).
        self._carry: deque = deque()
        self._generation = 0  # of the live stream's request generator
        self._last_break = grpc.StatusCode.UNAVAILABLE  # code of the last broken stream
        self._root_certificates = root_certificates
        self._channel_lock = threading.Lock()
        self._channel = channel_for(self.address, token, root_certificates)
        self._stub = ingest_pb2_grpc.IngestServiceStub(self._channel)
        self._thread: threading.Thread | None = None

    # -- public API --------------------------------------------------------------------------
    def register(self, description: str = "", timeout: float = 10.0) -> ingest_pb2.RegisterAgentResponse:
        """Register (idempotent), waiting up to ``timeout`` for the server; a TLS failure is raised at once."""
        request = ingest_pb2.RegisterAgentRequest(agent_id=self.agent_id, description=description)
        deadline = time.monotonic() + timeout
        while True:
            try:  # not wait_for_ready: that would hide why the connection fails until the deadline
                return self._stub.RegisterAgent(request, timeout=max(deadline - time.monotonic(), 0.05))
            except grpc.RpcError as error:
                if (error.code() is not grpc.StatusCode.UNAVAILABLE or time.monotonic() >= deadline
                        or is_tls_failure(error)):
                    raise
            if not self._fail_over():  # one server, or every one tried: wait a little before the next round
                time.sleep(min(0.2, max(deadline - time.monotonic(), 0)))

    def send_keyframe(self, seq: int, stamp: float, T_odom_keyframe: np.ndarray, points: np.ndarray,
                      labels: np.ndarray | None = None, timeout: float | None = None) -> int:
        """Queue a keyframe; blocks while the send queue is full (backpressure). Returns its request id."""
        return self.send(keyframe_request(self.agent_id, seq, stamp, T_odom_keyframe, points, labels), timeout)

    def send_observations(self, keyframe_seq: int, batch: int, static=(), dynamic=(), timeout: float | None = None) -> int:
        request = ingest_pb2.IngestRequest(observations=ingest_pb2.ObservationBatch(
            agent_id=self.agent_id, keyframe_seq=keyframe_seq, batch=batch,
            static_objects=list(static), dynamic_objects=list(dynamic)))
        return self.send(request, timeout)

    def send(self, request: ingest_pb2.IngestRequest, timeout: float | None = None) -> int:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"agent-{self.agent_id}-stream", daemon=True)
            self._thread.start()
        request.request_id = next(self._ids)
        self._send_queue.put(request, timeout=timeout)
        return request.request_id

    def submit_unary(self, request: ingest_pb2.IngestRequest, timeout: float = 10.0) -> ingest_pb2.IngestAck:
        """The unary fallback; raises grpc.RpcError on refusal."""
        request.request_id = request.request_id or next(self._ids)
        return self._stub.Submit(request, timeout=timeout)

    def pending(self) -> int:
        with self._lock:
            return len(self._unacked) + self._retrying + len(self._carry) + self._send_queue.qsize()

    def flush(self, timeout: float = 60.0) -> bool:
        """Wait until every queued message is acknowledged (or finally rejected, or given up)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while self._unacked or self._retrying or self._carry or not self._send_queue.empty():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._lock.wait(min(remaining, 0.1))
        return True

    def close(self, timeout: float = 30.0) -> None:
        self.flush(timeout)
        self._closing.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self._channel.close()

    def __enter__(self) -> "AgentClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the stream --------------------------------------------------------------------------
    def _requests(self, stream_done: threading.Event):
        """Resend what is unacknowledged, then new messages, until closing or the stream ends."""
        with self._lock:
            self._generation += 1
            generation = self._generation
            resend = [request for request, _ in self._unacked.values()]
        for request in resend:
            with self._lock:
                if self._exhausted(request.request_id, time.monotonic(), by_time=False):
                    # e.g. a message the server cannot even read, which breaks the stream every time
                    self._give_up(request.request_id, self._last_break, "the stream broke while it was in flight")
                    self._in_flight.release()
                    continue
                self._count_send(request.request_id)
            self.stats.resent += 1
            yield request
        while not self._closing.is_set() and not stream_done.is_set():
            if not self._in_flight.acquire(timeout=0.05):
                continue
            request = self._next_request()
            if request is None:
                self._in_flight.release()
                continue
            with self._lock:
                if generation != self._generation:  # this stream is dead and a newer one runs: it sends this
                    self._carry.appendleft(request)
                    self._in_flight.release()
                    return
                self._unacked[request.request_id] = (request, time.monotonic())
                self._count_send(request.request_id)
            self.stats.sent += 1
            yield request

    def _next_request(self) -> ingest_pb2.IngestRequest | None:
        with self._lock:
            if self._carry:
                return self._carry.popleft()
        try:
            return self._send_queue.get(timeout=0.05)
        except queue.Empty:
            return None

    def _fail_over(self) -> bool:
        """Switch to the next address (several given); False when there is one, or the round is complete."""
        if len(self.addresses) == 1:
            return False
        with self._channel_lock:
            index = (self.addresses.index(self.address) + 1) % len(self.addresses)
            old, self.address = self._channel, self.addresses[index]
            self._channel = channel_for(self.address, self.token, self._root_certificates)
            self._stub = ingest_pb2_grpc.IngestServiceStub(self._channel)
            self.stats.failovers += 1
        old.close()
        log.info("agent %s: failing over to %s", self.agent_id, self.address)
        return index != 0

    def _run(self) -> None:
        backoff = self._backoff[0]
        # one server: the stream waits for it to come back; several: an unreachable one fails over at once
        wait_for_ready = len(self.addresses) == 1
        while not self._closing.is_set():
            stream_done = threading.Event()
            try:
                for ack in self._stub.Stream(self._requests(stream_done), wait_for_ready=wait_for_ready):
                    self._on_ack(ack)
                    backoff = self._backoff[0]
                stream_done.set()
            except grpc.RpcError as error:
                stream_done.set()
                self._last_break = error.code()
                if error.code() in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
                    self._fail_all(error)
                    return
                log.info("agent %s: stream to %s broke (%s)", self.agent_id, self.address, error.code())
            if self._closing.is_set():
                break
            self.stats.reconnects += 1
            if self._fail_over():  # another replica may be up: no pause before trying it
                continue
            self._closing.wait(backoff)
            backoff = min(backoff * 2, self._backoff[1])

    def _on_ack(self, ack: ingest_pb2.IngestAck) -> None:
        code = CODE_BY_NUMBER.get(ack.code, grpc.StatusCode.UNKNOWN)
        with self._lock:
            entry = self._unacked.get(ack.request_id)
            if entry is None:
                return
            now = time.monotonic()
            retry = code not in FINAL_CODES and code is not grpc.StatusCode.OK and not ack.field
            if retry and self._exhausted(ack.request_id, now):
                self._give_up(ack.request_id, code, f"last answer: {ack.message}", ack.field)
            elif retry:  # overload, deadline, store unavailable: it goes out again after a pause
                request, _ = self._unacked.pop(ack.request_id)
                self._requeue(request, self._pause(ack.request_id))
            else:
                del self._unacked[ack.request_id]
                self._attempts.pop(ack.request_id, None)
                if code is grpc.StatusCode.OK:
                    self.stats.acked += 1
                    self.stats.duplicates += ack.duplicate
                    self.stats.ack_latencies_s.append(now - entry[1])
                else:
                    self.stats.rejected.append(Rejection(ack.request_id, code, ack.message, ack.field))
                    log.warning("agent %s: request %d rejected: %s %s", self.agent_id, ack.request_id, code, ack.message)
            self._lock.notify_all()
        self._in_flight.release()

    # the attempt bookkeeping below runs under self._lock
    def _count_send(self, request_id: int) -> None:
        sends, first = self._attempts.get(request_id, (0, time.monotonic()))
        self._attempts[request_id] = (sends + 1, first)

    def _exhausted(self, request_id: int, now: float, by_time: bool = True) -> bool:
        sends, first = self._attempts.get(request_id, (0, now))
        if self._max_attempts is not None and sends >= self._max_attempts:
            return True
        return by_time and self._retry_timeout_s is not None and now - first >= self._retry_timeout_s

    def _pause(self, request_id: int) -> float:
        """0.1 s after the first retryable answer, doubling per send up to max_backoff_s."""
        sends = self._attempts.get(request_id, (1, 0.0))[0]
        return min(0.1 * 2 ** max(sends - 1, 0), self._backoff[1])

    def _give_up(self, request_id: int, code: grpc.StatusCode, why: str, field: str = "") -> None:
        self._unacked.pop(request_id, None)
        sends, first = self._attempts.pop(request_id, (0, time.monotonic()))
        message = f"gave up after {sends} attempts in {time.monotonic() - first:.1f} s; {why}"
        self.stats.rejected.append(Rejection(request_id, code, message, field))
        log.error("agent %s: request %d %s (%s)", self.agent_id, request_id, message, code.name)
        self._lock.notify_all()

    def _requeue(self, request, delay_s: float) -> None:
        self._retrying += 1

        def put() -> None:
            self._send_queue.put(request)  # queued before the count drops, so flush() always sees it
            with self._lock:
                self._retrying -= 1
                self._lock.notify_all()

        timer = threading.Timer(delay_s, put)
        timer.daemon = True
        timer.start()

    def _fail_all(self, error: grpc.RpcError) -> None:
        with self._lock:
            for request_id in list(self._unacked):
                self.stats.rejected.append(Rejection(request_id, error.code(), error.details() or "", ""))
                self._in_flight.release()
            self._unacked.clear()
            self._attempts.clear()
            while not self._send_queue.empty():
                request = self._send_queue.get_nowait()
                self.stats.rejected.append(Rejection(request.request_id, error.code(), error.details() or "", ""))
            self._lock.notify_all()
        log.error("agent %s: %s: %s", self.agent_id, error.code(), error.details())


def static_observation(label: str, score: float, center, size, camera_id: str = "") -> ingest_pb2.StaticObservation:
    return ingest_pb2.StaticObservation(label=label, score=score, camera_id=camera_id, box=common_pb2.Box3D(
        center=common_pb2.Vector3(x=center[0], y=center[1], z=center[2]),
        size=common_pb2.Vector3(x=size[0], y=size[1], z=size[2])))
