"""One exception tree for the project; the wire layer maps these to gRPC status codes."""
from __future__ import annotations


class UrbansgError(Exception):
    """Base of every error this project raises on purpose."""


class ValidationError(UrbansgError):
    """Bad input. ``field`` names the offending field (dotted path into the message)."""

    def __init__(self, field: str, message: str, *, too_large: bool = False, out_of_range: bool = False):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.too_large = too_large
        self.out_of_range = out_of_range


class StoreError(UrbansgError):
    """The store refused or failed an operation."""


class QueryFailedError(StoreError):
    """A user's query failed because of its own text (syntax, unknown column, division by zero)."""


class SqlRefusedError(QueryFailedError):
    """A user's SQL was refused before or while it ran: not one read-only query, or it reached past the store."""


class QueryTimeoutError(StoreError):
    """A user's query ran past its statement timeout."""


class OverloadedError(UrbansgError):
    """Capacity is used up right now; the same request may succeed after a pause."""


class StoreLockedError(StoreError):
    """Another process holds the (single-writer) database."""


class WorkerLockedError(StoreError):
    """Another worker of the same role (SLAM worker, scene-graph builder) already runs on this store."""


class SchemaVersionError(StoreError):
    """The database is not at the migration head this code expects."""


class ConflictError(StoreError):
    """A different payload already exists under the same idempotency key."""


class NotFoundError(StoreError):
    """A referenced entity (agent, keyframe, node) does not exist."""


class InvariantError(StoreError):
    """A write would break a store invariant (overlapping versions, append-only log)."""
