"""Read-only SQL for analysts: a read-only connection or transaction, a row limit, a statement timeout."""
from __future__ import annotations

import threading

import sqlalchemy as sa

from graph_store.engine import create_store_engine, dialect_of
from graph_store.migrate import require_head
from graph_store.scene_reads import current_revision
from urbansg.core.errors import QueryFailedError, QueryTimeoutError, StoreError
from urbansg.core.results import Geometry, QueryResult


def run_readonly_query(url: str, sql: str, *, max_rows: int = 10_000, timeout_s: float = 30.0) -> QueryResult:
    engine = create_store_engine(url, read_only=True)
    try:
        require_head(engine, url)
        with engine.connect() as conn:
            return run_user_statement(conn, sql, max_rows, timeout_s, dialect_of(url))
    finally:
        engine.dispose()


def timeout_error(timeout_s: float, detail: str) -> QueryTimeoutError:
    return QueryTimeoutError(f"the query ran longer than the statement timeout ({timeout_s:g} s): {detail}")


def run_user_statement(conn: sa.Connection, sql: str, max_rows: int, timeout_s: float, dialect: str) -> QueryResult:
    """Run ``sql`` on a connection already made read-only by the caller (a read-only engine or a checked SELECT).
    The graph revision is read first in the same snapshot (REPEATABLE READ on PostgreSQL; DuckDB's transaction)."""
    timer = None
    if dialect == "postgresql":
        conn.exec_driver_sql("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ, READ ONLY")
        conn.exec_driver_sql(f"SET LOCAL statement_timeout = {int(timeout_s * 1000)}")
    revision = current_revision(conn)
    if dialect != "postgresql":  # DuckDB has no statement timeout: interrupt the connection when the time is up
        raw = conn.connection.driver_connection
        timer = threading.Timer(timeout_s, raw.interrupt)
        timer.start()
    try:
        result = conn.exec_driver_sql(sql)
        if not result.returns_rows:
            return QueryResult((), (), False, revision)
        columns = tuple(result.keys())
        spatial = _geometry_columns(conn, result.cursor.description, dialect)
        rows = result.fetchmany(max_rows + 1)
    except sa.exc.DBAPIError as exc:
        raise _user_error(exc, timeout_s) from exc
    finally:
        if timer is not None:
            timer.cancel()
    return QueryResult(columns, tuple(_with_geometry(tuple(r), spatial) for r in rows[:max_rows]), len(rows) > max_rows,
                       revision)


def _geometry_columns(conn: sa.Connection, description, dialect: str) -> frozenset[int]:
    """Which result columns hold geometry: DuckDB names the type; PostgreSQL gives the OID of PostGIS's type."""
    if dialect == "postgresql":
        oid = conn.exec_driver_sql("SELECT to_regtype('geometry')::oid").scalar()
        return frozenset(i for i, d in enumerate(description) if oid is not None and d[1] == oid)
    return frozenset(i for i, d in enumerate(description) if str(d[1]).upper() == "GEOMETRY")


def _with_geometry(row: tuple, spatial: frozenset[int]) -> tuple:
    """DuckDB hands geometry over as WKB bytes, psycopg as hex EWKB text: both become Geometry values."""
    if not spatial:
        return row
    return tuple(Geometry(bytes.fromhex(v) if isinstance(v, str) else bytes(v)) if i in spatial and v is not None
                 else v for i, v in enumerate(row))


def _user_error(exc: sa.exc.DBAPIError, timeout_s: float) -> StoreError:
    return user_error_of(exc.orig if exc.orig is not None else exc, timeout_s)


_CURABLE_SQLSTATES = ("08", "53", "57P", "58", "XX")  # connection, resources, shutdown, internal: resend later


def user_error_of(error: BaseException, timeout_s: float) -> StoreError:
    """The typed error for a failed user statement: its own fault, a timeout, or the database's (resend later)."""
    import duckdb

    message = (str(error).strip().splitlines() or [type(error).__name__])[0]
    state = getattr(error, "sqlstate", None) or ""
    if isinstance(error, duckdb.InterruptException) or state == "57014":
        return timeout_error(timeout_s, message)
    if isinstance(error, (duckdb.IOException, duckdb.ConnectionException)) or state.startswith(_CURABLE_SQLSTATES):
        return StoreError(f"the database could not run the query ({message}); resend later")
    return QueryFailedError(f"query failed: {message}")
