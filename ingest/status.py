"""Refusing a call with a status that names the offending field, the one way every servicer does it: the field in
the trailing metadata key ``urbansg-field`` (what clients read since v1) and as a ``google.rpc.BadRequest`` field
violation in the rich status details (``grpc-status-details-bin``, what gRPC tooling reads; grpcio-status)."""
from __future__ import annotations

from collections import namedtuple

import grpc

FIELD_METADATA_KEY = "urbansg-field"
DETAILS_KEY = "grpc-status-details-bin"


class _Status(namedtuple("_Status", ("code", "details", "trailing_metadata")), grpc.Status):
    pass


def abort(context: grpc.ServicerContext, code: grpc.StatusCode, message: str, field: str = ""):
    """End the call with ``code`` and ``message``; with ``field``, name it both ways (raises, as context.abort)."""
    if not field:
        context.abort(code, message)
    from google.protobuf import any_pb2
    from google.rpc import error_details_pb2, status_pb2

    violation = error_details_pb2.BadRequest(field_violations=[
        error_details_pb2.BadRequest.FieldViolation(field=field, description=message)])
    detail = any_pb2.Any()
    detail.Pack(violation)
    rich = status_pb2.Status(code=code.value[0], message=message, details=[detail])
    context.abort_with_status(_Status(code, message, ((FIELD_METADATA_KEY, field),
                                                      (DETAILS_KEY, rich.SerializeToString()))))


def field_violations(error: grpc.RpcError) -> list[tuple[str, str]]:
    """(field, description) of the BadRequest details of a refused call ([] when it has none)."""
    from google.rpc import error_details_pb2, status_pb2

    for key, value in error.trailing_metadata() or ():
        if key == DETAILS_KEY:
            out = []
            for detail in status_pb2.Status.FromString(value).details:
                if detail.Is(error_details_pb2.BadRequest.DESCRIPTOR):
                    violation = error_details_pb2.BadRequest()
                    detail.Unpack(violation)
                    out += [(v.field, v.description) for v in violation.field_violations]
            return out
    return []
