"""Thin gRPC servicers: validate, authorise, delegate to the writer/store, map outcomes to codes.

UNAVAILABLE is reserved for what a resend can cure (the store down, full, locked); a failure caused by the
message itself is INVALID_ARGUMENT naming the field, so that clients stop resending it.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future, TimeoutError as FutureTimeout
from dataclasses import dataclass

import grpc

from urbansg.core.records import WriteStatus
from graph_store.store import Store
from ingest import validate
from ingest.auth import Authenticator, Principal
from ingest.status import abort
from ingest.wire import limits_message, pose_revision_message
from graph_store.driver_errors import refused_for_its_data, store_refusal
from ingest.writer import IngestWriter
from urbansg.core.config import IngestSettings
from urbansg.core.errors import OverloadedError, UrbansgError, ValidationError
from urbansg.core.metrics import ServerMetrics
from urbansg.v1 import ingest_pb2, ingest_pb2_grpc, transforms_pb2, transforms_pb2_grpc

log = logging.getLogger(__name__)

WRITE_CODES = {
    WriteStatus.STORED: grpc.StatusCode.OK,
    WriteStatus.DUPLICATE: grpc.StatusCode.OK,
    WriteStatus.CONFLICT: grpc.StatusCode.ALREADY_EXISTS,
    WriteStatus.UNKNOWN_AGENT: grpc.StatusCode.FAILED_PRECONDITION,
    WriteStatus.MISSING_KEYFRAME: grpc.StatusCode.FAILED_PRECONDITION,
}


@dataclass(frozen=True)
class Answer:
    code: grpc.StatusCode
    message: str = ""
    field: str = ""
    duplicate: bool = False

    def ack(self, request_id: int) -> ingest_pb2.IngestAck:
        return ingest_pb2.IngestAck(request_id=request_id, code=self.code.value[0], message=self.message,
                                    field=self.field, duplicate=self.duplicate)


def answer_for(error: UrbansgError, hint: str = "") -> Answer:
    """The answer to one of the project's errors: its status (urbansg.core.errors), message and field."""
    return Answer(getattr(grpc.StatusCode, error.grpc_code), f"{error}{hint}", error.field)


class IngestCore:
    """Turns one IngestRequest into a queued write (or an immediate refusal), then into an Answer."""

    def __init__(self, writer: IngestWriter, limits: IngestSettings):
        self.writer = writer
        self.limits = limits

    def start(self, request: ingest_pb2.IngestRequest, principal: Principal) -> Answer | Future:
        if not isinstance(request, ingest_pb2.IngestRequest):  # the interceptor's stand-in for unparsable bytes
            return Answer(grpc.StatusCode.INVALID_ARGUMENT,
                          getattr(request, "message", "request: the bytes are not a valid message"), "request")
        try:
            record = self._record(request)
        except ValidationError as error:
            return answer_for(error)
        if not principal.may_write_as(record.agent_id):
            return Answer(grpc.StatusCode.PERMISSION_DENIED,
                          f"this token may not write as agent {record.agent_id!r}", _agent_field(request))
        try:
            return self.writer.submit(record)
        except OverloadedError as exc:
            return answer_for(exc, "; resend after a pause (ingest is idempotent)")

    def _record(self, request):
        which = request.WhichOneof("payload")
        if which == "keyframe":
            return validate.keyframe_record(request.keyframe, self.limits, time.time())
        if which == "observations":
            return validate.observation_batch_record(request.observations, self.limits)
        raise ValidationError("payload", "required: set keyframe or observations")

    def finish(self, started: Answer | Future, timeout: float) -> Answer:
        if isinstance(started, Answer):
            return started
        try:
            outcome = started.result(timeout=max(timeout, 0.0))
        except FutureTimeout:
            return Answer(grpc.StatusCode.DEADLINE_EXCEEDED,
                          f"not confirmed within {timeout:.1f} s; resend it (ingest is idempotent)")
        except ValidationError as error:  # the writer: the store refused this record's data
            return answer_for(error)
        except Exception as exc:  # noqa: BLE001 - the store failed; the client may retry
            log.error("write failed: %s", exc)
            return Answer(grpc.StatusCode.UNAVAILABLE, f"the store could not commit ({type(exc).__name__}); resend later")
        return Answer(WRITE_CODES[outcome.status], outcome.message, duplicate=outcome.status is WriteStatus.DUPLICATE)


def _kind(request) -> str:
    """The payload's name for the metrics ("invalid": unparsable bytes)."""
    return (request.WhichOneof("payload") or "none") if isinstance(request, ingest_pb2.IngestRequest) else "invalid"


def _agent_field(request) -> str:
    return f"{request.WhichOneof('payload')}.agent_id"


def _deadline(context: grpc.ServicerContext, default_s: float) -> float:
    remaining = context.time_remaining()
    return default_s if remaining is None else min(remaining, default_s)


class IngestServicer(ingest_pb2_grpc.IngestServiceServicer):
    def __init__(self, store: Store, core: IngestCore, authenticator: Authenticator, max_in_flight: int = 64,
                 metrics: ServerMetrics | None = None):
        self.store = store
        self.core = core
        self.auth = authenticator
        self.max_in_flight = max_in_flight
        self.metrics = metrics or ServerMetrics()

    def _answered(self, request, answer: Answer, since: float) -> Answer:
        self.metrics.answered(_kind(request), answer.code.name, answer.duplicate, time.monotonic() - since)
        return answer

    def RegisterAgent(self, request, context):
        principal = self.auth.of_context(context)
        try:
            agent_id = validate.check_agent_id(request.agent_id, "agent_id")
            description = validate.check_description(request.description, "description")
        except ValidationError as error:
            _abort(context, answer_for(error))
        if not principal.may_write_as(agent_id):
            _abort(context, Answer(grpc.StatusCode.PERMISSION_DENIED,
                                   f"this token may not register agent {agent_id!r}", "agent_id"))
        try:
            agent = self.store.register_agent(agent_id, description)
        except Exception as exc:  # noqa: BLE001 - mapped like an ingest write's failure
            if refused_for_its_data(exc):  # the id is validated: only the description is left
                _abort(context, answer_for(store_refusal(exc, "description")))
            log.error("registering agent %r failed: %s", agent_id, exc)
            _abort(context, Answer(grpc.StatusCode.UNAVAILABLE,
                                   f"the store could not register the agent ({type(exc).__name__}); retry later"))
        return ingest_pb2.RegisterAgentResponse(
            agent_id=agent.agent_id, created=agent.created, has_keyframes=agent.last_keyframe_seq is not None,
            last_keyframe_seq=agent.last_keyframe_seq or 0, server_time=time.time(),
            limits=limits_message(self.core.limits))

    def Submit(self, request, context):
        principal = self.auth.of_context(context)
        since = time.monotonic()
        answer = self._answered(request, self.core.finish(self.core.start(request, principal),
                                                          _deadline(context, self.core.limits.server_deadline_s)), since)
        if answer.code is not grpc.StatusCode.OK:
            _abort(context, answer)
        return answer.ack(request.request_id)

    def Stream(self, request_iterator, context):
        principal = self.auth.of_context(context)
        pending: queue.Queue = queue.Queue(maxsize=self.max_in_flight)

        def read_requests() -> None:  # pipelining: keep reading while earlier writes commit
            try:
                for request in request_iterator:
                    # an unparsable message has no request_id: its ack carries 0, and the stream goes on
                    since = time.monotonic()
                    pending.put((request, since, self.core.start(request, principal)))
            except Exception:  # noqa: BLE001 - the client went away or cancelled
                pass
            finally:
                pending.put(None)

        threading.Thread(target=read_requests, name="ingest-stream-reader", daemon=True).start()
        while (item := pending.get()) is not None:
            request, since, started = item
            answer = self.core.finish(started, _deadline(context, self.core.limits.server_deadline_s))
            yield self._answered(request, answer, since).ack(getattr(request, "request_id", 0))


def _abort(context: grpc.ServicerContext, answer: Answer):
    abort(context, answer.code, answer.message, answer.field)


class TransformsServicer(transforms_pb2_grpc.TransformsServiceServicer):
    """Streams stored pose-graph revisions. The SLAM worker is another thread or process: on PostgreSQL its
    revisions wake the streams (Store.changes), on DuckDB they poll the store every ``poll_s``."""

    poll_s = 0.2
    fallback_s = 5.0  # woken by notifications, a stream still looks this often

    def __init__(self, store: Store, authenticator: Authenticator, stopping: threading.Event):
        self.store = store
        self.auth = authenticator
        self.stopping = stopping

    def _authorise(self, context) -> None:
        if "transforms" not in self.auth.of_context(context).scopes:
            context.abort(grpc.StatusCode.PERMISSION_DENIED, "this token may not read transforms")

    @staticmethod
    def _read(context, read):
        try:
            return read()
        except Exception as exc:  # noqa: BLE001 - the store is down or busy (a request cannot make a read fail)
            log.error("reading pose revisions failed: %s", exc)
            context.abort(grpc.StatusCode.UNAVAILABLE, f"the store could not be read ({type(exc).__name__}); retry later")

    def Subscribe(self, request, context):
        self._authorise(context)
        last = request.after_revision
        agents = list(request.agent_ids) or None
        changes = self.store.changes("pose_revisions")
        while context.is_active() and not self.stopping.is_set():
            seen = changes.generation
            revisions = self._read(context, lambda: self.store.pose_revisions_after(last, agents, limit=50))
            for revision in revisions:
                yield pose_revision_message(revision)
                last = revision.revision
            if not revisions:
                changes.wait(seen, self.poll_s, self.fallback_s, self.stopping)

    def GetLatest(self, request, context):
        self._authorise(context)
        latest = self._read(context, lambda: self.store.latest_pose_revision(list(request.agent_ids) or None))
        if latest is None:
            context.abort(grpc.StatusCode.NOT_FOUND, "no pose-graph revision yet (the SLAM worker has published none)")
        return pose_revision_message(latest)


__all__ = ["IngestServicer", "TransformsServicer", "IngestCore", "Answer", "transforms_pb2"]
