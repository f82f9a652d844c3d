"""One exception tree for the project, and the one place that says which gRPC status each error is answered with.

Every error carries ``grpc_code`` (the name of a ``grpc.StatusCode``; a name, so this ground-floor module imports no
grpc) and ``field`` (the request field it is about, "" when none). The servicers answer
``getattr(grpc.StatusCode, exc.grpc_code)`` with ``str(exc)`` and ``exc.field``; nothing reads the message text to
choose a code."""
from __future__ import annotations


class UrbansgError(Exception):
    """Base of every error this project raises on purpose."""

    grpc_code = "FAILED_PRECONDITION"
    field = ""


class ValidationError(UrbansgError):
    """Bad input. ``field`` names the offending field (dotted path into the message)."""

    def __init__(self, field: str, message: str, *, too_large: bool = False, out_of_range: bool = False):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.too_large = too_large
        self.out_of_range = out_of_range

    @property
    def grpc_code(self) -> str:
        return "RESOURCE_EXHAUSTED" if self.too_large else "OUT_OF_RANGE" if self.out_of_range else "INVALID_ARGUMENT"


class StoreError(UrbansgError):
    """The store refused or failed an operation."""

    grpc_code = "UNAVAILABLE"  # the database is unreachable or failing: a resend may work


class QueryFailedError(StoreError):
    """A user's query failed because of its own text (syntax, unknown column, division by zero)."""

    grpc_code = "INVALID_ARGUMENT"
    field = "sql"


class SqlRefusedError(QueryFailedError):
    """A user's SQL was refused before or while it ran: not one read-only query, or it reached past the store."""


class QueryTimeoutError(StoreError):
    """A user's query ran past its statement timeout."""

    grpc_code = "DEADLINE_EXCEEDED"
    field = "timeout_s"


class OverloadedError(UrbansgError):
    """Capacity is used up right now; the same request may succeed after a pause."""

    grpc_code = "RESOURCE_EXHAUSTED"


class StoreLockedError(StoreError):
    """Another process holds the (single-writer) database."""


class WorkerLockedError(StoreError):
    """Another worker of the same role (SLAM worker, scene-graph builder) already runs on this store."""


class StaleLeaseError(StoreError):
    """A worker's lease on its role ended (another worker took the role over): its revision is refused."""

    grpc_code = "ABORTED"


class ReplicaLagError(StoreError):
    """A standby has not replayed the graph revision asked for (yet): retry, or ask the primary. UNAVAILABLE."""

    def __init__(self, message: str, field: str = ""):
        super().__init__(message)
        self.field = field


class SchemaVersionError(StoreError):
    """The database is not at the migration head this code expects."""


class NotFoundError(StoreError):
    """A referenced entity (agent, keyframe, node) does not exist; ``field``: the request field that named it."""

    grpc_code = "NOT_FOUND"

    def __init__(self, message: str, field: str = ""):
        super().__init__(message)
        self.field = field


class InvariantError(StoreError):
    """A write would break a store invariant (overlapping versions, append-only log)."""


class ModelUnavailableError(UrbansgError):
    """A model the request needs is not installed (the open-vocabulary text filter without its weights)."""

    grpc_code = "FAILED_PRECONDITION"
    field = "text"


class RunFailedError(UrbansgError):
    """A run a command started (the demo's server or agents) failed; the message says which and how."""

    grpc_code = "INTERNAL"


class UsageError(UrbansgError):
    """A command or call was used in a way that cannot work (options that do not fit together, a missing file)."""

    grpc_code = "INVALID_ARGUMENT"


class ConfigError(UrbansgError):
    """The configuration (file or URBANSG_* variable) has a bad value; the message names the setting."""

    grpc_code = "INVALID_ARGUMENT"


class DatabaseUnreachableError(StoreError):
    """The database cannot be reached (server down, wrong URL, a DuckDB file that does not exist)."""


class NoGeodeticOriginError(UrbansgError):
    """The store's world frame is not tied to the Earth (no geodetic origin recorded): no lon/lat to give."""

    grpc_code = "FAILED_PRECONDITION"


class OriginConflictError(UrbansgError):
    """A geodetic origin other than the one the store has recorded: it would move everything already stored."""

    grpc_code = "FAILED_PRECONDITION"
    field = "origin"
