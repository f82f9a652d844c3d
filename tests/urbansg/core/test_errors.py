"""urbansg.core.errors is the one place that gives each error its gRPC status and field; the servicers answer by type,
never by reading the message (before, the query servicer searched the text for a field name)."""
from __future__ import annotations

import grpc
import pytest

from ingest.servicers import answer_for
from urbansg.core import errors


def _subclasses(cls):
    for sub in cls.__subclasses__():
        yield sub
        yield from _subclasses(sub)


def test_every_error_names_a_real_status_code():
    classes = [errors.UrbansgError, *_subclasses(errors.UrbansgError)]
    assert len(classes) >= 12
    for cls in classes:
        if isinstance(cls.grpc_code, property):  # ValidationError: by its flags (the cases below)
            continue
        assert isinstance(getattr(grpc.StatusCode, cls.grpc_code), grpc.StatusCode), cls


@pytest.mark.parametrize("error, code, field", [
    (errors.ValidationError("keyframe.points", "empty"), grpc.StatusCode.INVALID_ARGUMENT, "keyframe.points"),
    (errors.ValidationError("keyframe.points", "too many", too_large=True), grpc.StatusCode.RESOURCE_EXHAUSTED,
     "keyframe.points"),
    (errors.ValidationError("stamp", "in the future", out_of_range=True), grpc.StatusCode.OUT_OF_RANGE, "stamp"),
    (errors.NotFoundError("there is nothing by that id", field="near_node"), grpc.StatusCode.NOT_FOUND, "near_node"),
    (errors.QueryTimeoutError("ran 5 s"), grpc.StatusCode.DEADLINE_EXCEEDED, "timeout_s"),
    (errors.SqlRefusedError("not one query"), grpc.StatusCode.INVALID_ARGUMENT, "sql"),
    (errors.OverloadedError("queue full"), grpc.StatusCode.RESOURCE_EXHAUSTED, ""),
    (errors.StoreLockedError("held"), grpc.StatusCode.UNAVAILABLE, ""),
    (errors.ModelUnavailableError("pip install it"), grpc.StatusCode.FAILED_PRECONDITION, "text"),
])
def test_the_answer_comes_from_the_type_not_the_text(error, code, field):
    answer = answer_for(error)
    assert (answer.code, answer.field, answer.message) == (code, field, str(error))
