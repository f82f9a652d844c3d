"""Which store exceptions mean "this data does not fit" (the writer answers INVALID_ARGUMENT: a resend cannot help)
rather than "the store is failing" (UNAVAILABLE: a resend may succeed)."""
from __future__ import annotations

import duckdb
import pyarrow as pa
import sqlalchemy as sa

try:  # the [postgres] extra; without it no PostgreSQL store exists to raise these
    import psycopg
except ImportError:  # pragma: no cover - exercised by tests/test_packaging.py in a subprocess
    psycopg = None

from urbansg.core.errors import ValidationError

# Driver errors that mean "this data does not fit" (SQLSTATE class 22 and its DuckDB counterparts, values Arrow
# cannot convert): the same data fails the same way every time.
_DATA_ERRORS = (duckdb.DataError, pa.ArrowInvalid, OverflowError) + ((psycopg.DataError,) if psycopg else ())
# Constraint violations that depend on the row alone. Unique and foreign-key violations are left out: on
# PostgreSQL another writer may have raced this one, and a resend is then decided afresh (DUPLICATE, ...).
_ROW_CONSTRAINTS = (psycopg.errors.CheckViolation, psycopg.errors.NotNullViolation) if psycopg else ()
_DUCKDB_ROW_CONSTRAINTS = ("Constraint Error: CHECK constraint", "Constraint Error: NOT NULL constraint")


def _driver_error(exc: BaseException) -> BaseException:
    """The driver's own exception (SQLAlchemy wraps those of statements it runs; bulk inserts raise them bare)."""
    return exc.orig if isinstance(exc, sa.exc.StatementError) and exc.orig is not None else exc


def refused_for_its_data(exc: BaseException) -> bool:
    """True when a store exception was caused by the values written, not by the store's state."""
    cause = _driver_error(exc)
    if isinstance(cause, _DATA_ERRORS + _ROW_CONSTRAINTS):
        return True
    return isinstance(cause, duckdb.ConstraintException) and str(cause).startswith(_DUCKDB_ROW_CONSTRAINTS)


def store_refusal(exc: BaseException, field: str) -> ValidationError:
    """The ValidationError to answer for a store exception caused by the data of ``field``."""
    cause = _driver_error(exc)
    detail = (str(cause).strip().splitlines() or [""])[0]
    return ValidationError(field, f"the store cannot hold this value ({type(cause).__name__}: {detail})")
