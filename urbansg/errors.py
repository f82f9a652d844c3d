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


class StoreLockedError(StoreError):
    """Another process holds the (single-writer) database."""


class SchemaVersionError(StoreError):
    """The database is not at the migration head this code expects."""


class ConflictError(StoreError):
    """A different payload already exists under the same idempotency key."""


class NotFoundError(StoreError):
    """A referenced entity (agent, keyframe, node) does not exist."""


class InvariantError(StoreError):
    """A write would break a store invariant (overlapping versions, append-only log)."""
