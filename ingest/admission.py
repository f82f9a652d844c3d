"""Authentication, then admission, for every RPC of the server: one interceptor.

gRPC's own ``maximum_concurrent_rpcs`` is one counter for all calls, so idle open streams (reflection, health
watches) or one principal's subscriptions could fill it and lock every agent out. Here each call first proves
who it is (health and reflection are open by design), then takes a slot of its CLASS, and of its principal
within the class; a call that finds no free slot gets RESOURCE_EXHAUSTED at once. Ingest's slots are its own,
so no number of streams of other classes can take them. Request streams that send nothing for
``idle_stream_s`` and open streams older than ``open_stream_max_s`` are cancelled.

The same wrapper replaces gRPC's deserializer, so an unparsable message is answered INVALID_ARGUMENT (field
``request``) instead of gRPC's INTERNAL; the Ingest ``Stream`` call gets an ack for it and goes on.
"""
from __future__ import annotations

import threading
from collections import Counter
from dataclasses import dataclass

import grpc

from ingest.status import abort
from google.protobuf.message import DecodeError

from ingest.auth import Authenticator, bearer_token
from urbansg.core.config import IngestSettings

OPEN_METHOD_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")
LONG_LIVED_METHODS = frozenset({"/urbansg.v1.TransformsService/Subscribe", "/urbansg.v1.QueryService/SubscribeEvents"})
OPEN_STREAM_METHODS = frozenset({"/grpc.health.v1.Health/Watch"})  # and every reflection call


class UnparsableMessage:
    """Stands in for a request whose bytes are not a valid protobuf message."""

    def __init__(self, error: Exception):
        self.error = error

    @property
    def message(self) -> str:
        return f"request: the bytes are not a valid message of this call ({self.error or 'decode error'})"


@dataclass
class CallClass:
    """Slots of one class of calls: ``limit`` in all, ``per_principal`` for any one caller."""

    name: str
    limit: int
    per_principal: int

    def __post_init__(self):
        self._lock = threading.Lock()
        self._by_principal: Counter = Counter()
        self._total = 0

    def try_acquire(self, principal: str) -> str | None:
        """None if admitted, else why not."""
        with self._lock:
            if self._total >= self.limit:
                return f"all {self.limit} {self.name} slots of this server are in use"
            if self._by_principal[principal] >= self.per_principal:
                return f"this caller already holds {self.per_principal} {self.name} slots, its most"
            self._total += 1
            self._by_principal[principal] += 1
            return None

    def release(self, principal: str) -> None:
        with self._lock:
            self._total -= 1
            self._by_principal[principal] -= 1
            if self._by_principal[principal] <= 0:
                del self._by_principal[principal]


def call_classes(limits: IngestSettings) -> dict[str, CallClass]:
    return {
        "ingest": CallClass("ingest", limits.max_ingest_calls, limits.max_ingest_calls_per_caller),
        "query": CallClass("query", limits.max_query_calls, limits.max_query_calls_per_caller),
        "stream": CallClass("subscription", limits.max_subscriptions, limits.max_subscriptions_per_caller),
        "open": CallClass("unauthenticated call", limits.max_open_calls, limits.max_open_calls),
        "open_stream": CallClass("unauthenticated stream", limits.max_open_streams, limits.max_open_streams),
    }


def thread_pool_size(limits: IngestSettings) -> int:
    """Every admitted call can hold a thread at once, with room left to refuse the rest quickly."""
    return sum(c.limit for c in call_classes(limits).values()) + 8


def is_open_stream(method: str) -> bool:
    return method in OPEN_STREAM_METHODS or method.startswith("/grpc.reflection.")


def class_of(method: str) -> str:
    if is_open_stream(method):
        return "open_stream"
    if method.startswith(OPEN_METHOD_PREFIXES):
        return "open"
    if method.startswith("/urbansg.v1.IngestService/"):
        return "ingest"
    if method in LONG_LIVED_METHODS:
        return "stream"
    return "query"


class AdmissionInterceptor(grpc.ServerInterceptor):
    def __init__(self, authenticator: Authenticator, limits: IngestSettings):
        self.authenticator = authenticator
        self.limits = limits
        self.classes = call_classes(limits)

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        if handler is None:
            return None
        method = handler_call_details.method
        kind = class_of(method)
        refusal = None
        principal_key = "open"
        if not kind.startswith("open"):
            metadata = handler_call_details.invocation_metadata
            principal = self.authenticator.principal(metadata)
            if principal is None:
                refusal = (grpc.StatusCode.UNAUTHENTICATED,
                           "missing bearer token: send metadata 'authorization: Bearer <token>'"
                           if bearer_token(metadata) is None else "unknown bearer token")
            else:
                principal_key = None if principal.insecure else principal.name  # insecure: one key per peer
        return _wrap(handler, _Admission(self, kind, method, principal_key, refusal))


@dataclass
class _Admission:
    owner: AdmissionInterceptor
    kind: str
    method: str
    principal_key: str | None
    refusal: tuple | None

    def enter(self, context) -> None:
        """Admit the call or abort it; the slot is released when the RPC ends, however it ends."""
        if self.refusal is not None:
            context.abort(*self.refusal)
        key = self.principal_key or context.peer()
        call_class = self.owner.classes[self.kind]
        why = call_class.try_acquire(key)
        if why is not None:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, f"{why}; retry after a pause")
        released = threading.Event()

        def release() -> None:
            if not released.is_set():
                released.set()
                call_class.release(key)

        if not context.add_callback(release):
            release()
        if is_open_stream(self.method):
            _cancel_after(context, self.owner.limits.open_stream_max_s, released)

    def guard_requests(self, iterator, context):
        """Requests of a stream: unparsable ones handled, silence beyond idle_stream_s ends the call."""
        idle_s = self.owner.limits.idle_stream_s
        if self.method.startswith("/grpc.reflection."):
            idle_s = min(idle_s, self.owner.limits.open_stream_idle_s)
        watchdog = _IdleWatchdog(context, idle_s)
        try:
            for request in iterator:
                watchdog.touch()
                if isinstance(request, UnparsableMessage) and self.method != "/urbansg.v1.IngestService/Stream":
                    context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message)
                yield request
        finally:
            watchdog.stop()


class _IdleWatchdog:
    def __init__(self, context, idle_s: float):
        self.context = context
        self.idle_s = idle_s
        self._touched = threading.Event()
        self._stopped = threading.Event()
        threading.Thread(target=self._run, name="idle-watchdog", daemon=True).start()

    def _run(self) -> None:
        while not self._stopped.is_set():
            self._touched.clear()
            if self._stopped.wait(self.idle_s):
                return
            if not self._touched.is_set():
                self.context.cancel()
                return

    def touch(self) -> None:
        self._touched.set()

    def stop(self) -> None:
        self._stopped.set()


def _cancel_after(context, seconds: float, ended: threading.Event) -> None:
    def run() -> None:
        if not ended.wait(seconds):
            context.cancel()

    threading.Thread(target=run, name="stream-lifetime", daemon=True).start()


def _tolerant(deserializer):
    if deserializer is None:
        return None

    def parse(data: bytes):
        try:
            return deserializer(data)
        except (DecodeError, ValueError, UnicodeDecodeError, RuntimeError) as exc:
            return UnparsableMessage(exc)

    return parse


def _wrap(handler, admission: _Admission):
    """The same handler, with admission around its behaviour and a deserializer that never raises."""
    if handler.request_streaming and handler.response_streaming:
        inner, factory = handler.stream_stream, grpc.stream_stream_rpc_method_handler

        def behaviour(iterator, context):
            admission.enter(context)
            yield from inner(admission.guard_requests(iterator, context), context)
    elif handler.request_streaming:
        inner, factory = handler.stream_unary, grpc.stream_unary_rpc_method_handler

        def behaviour(iterator, context):
            admission.enter(context)
            return inner(admission.guard_requests(iterator, context), context)
    elif handler.response_streaming:
        inner, factory = handler.unary_stream, grpc.unary_stream_rpc_method_handler

        def behaviour(request, context):
            admission.enter(context)
            _refuse_unparsable(request, context)
            yield from inner(request, context)
    else:
        inner, factory = handler.unary_unary, grpc.unary_unary_rpc_method_handler

        def behaviour(request, context):
            admission.enter(context)
            _refuse_unparsable(request, context)
            return inner(request, context)
    return factory(behaviour, request_deserializer=_tolerant(handler.request_deserializer),
                   response_serializer=handler.response_serializer)


def _refuse_unparsable(request, context) -> None:
    if isinstance(request, UnparsableMessage):
        abort(context, grpc.StatusCode.INVALID_ARGUMENT, request.message, "request")
