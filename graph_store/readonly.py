"""Read-only SQL for analysts: a read-only connection or transaction, a row limit, a statement timeout."""
from __future__ import annotations

import csv
import io
import json
import threading
from dataclasses import dataclass

import sqlalchemy as sa

from graph_store.engine import create_store_engine, dialect_of
from graph_store.migrate import require_head
from urbansg.errors import StoreError


@dataclass(frozen=True)
class QueryResult:
    columns: tuple[str, ...]
    rows: tuple[tuple, ...]
    truncated: bool  # more rows existed than the limit


def run_readonly_query(url: str, sql: str, *, max_rows: int = 10_000, timeout_s: float = 30.0) -> QueryResult:
    engine = create_store_engine(url, read_only=True)
    try:
        require_head(engine, url)
        with engine.connect() as conn:
            return _run(conn, sql, max_rows, timeout_s, dialect_of(url))
    finally:
        engine.dispose()


def readonly_query(store, sql: str, *, max_rows: int = 10_000, timeout_s: float = 30.0) -> QueryResult:
    """Read-only SQL through an open Store (e.g. inside the server process, which holds the DuckDB file).

    PostgreSQL runs it in a READ ONLY transaction. An in-process DuckDB connection cannot be made read-only,
    so only single SELECT-like statements are let through (DuckDB's own parser classifies them).
    """
    if store.dialect == "duckdb":
        _require_select(sql)
    with store.engine.connect() as conn:
        return _run(conn, sql, max_rows, timeout_s, store.dialect)


_READ_STATEMENTS = ("SELECT", "EXPLAIN")


def _require_select(sql: str) -> None:
    import duckdb

    try:
        statements = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise StoreError(f"query failed: {str(exc).splitlines()[0]}") from exc
    kinds = [s.type.name for s in statements]
    if len(kinds) != 1 or kinds[0] not in _READ_STATEMENTS:
        raise StoreError(f"query refused: only one read-only statement (SELECT) is allowed here, got {kinds or 'none'}")


def _run(conn: sa.Connection, sql: str, max_rows: int, timeout_s: float, dialect: str) -> QueryResult:
    timer = None
    if dialect == "postgresql":
        conn.exec_driver_sql("SET TRANSACTION READ ONLY")
        conn.exec_driver_sql(f"SET LOCAL statement_timeout = {int(timeout_s * 1000)}")
    else:  # DuckDB has no statement timeout: interrupt the connection when the time is up
        raw = conn.connection.driver_connection
        timer = threading.Timer(timeout_s, raw.interrupt)
        timer.start()
    try:
        result = conn.exec_driver_sql(sql)
        if not result.returns_rows:
            return QueryResult((), (), False)
        columns = tuple(result.keys())
        rows = result.fetchmany(max_rows + 1)
    except sa.exc.DBAPIError as exc:
        message = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
        if "interrupt" in message.lower() or "statement timeout" in message.lower():
            message = f"the query ran longer than the statement timeout ({timeout_s:g} s): {message}"
        raise StoreError(f"query failed: {message}") from exc
    finally:
        if timer is not None:
            timer.cancel()
    return QueryResult(columns, tuple(tuple(r) for r in rows[:max_rows]), len(rows) > max_rows)


def _cell(value) -> str:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return f"<{len(bytes(value))} bytes>"
    if isinstance(value, float):
        return f"{value:.6g}"
    return "" if value is None else str(value)


def format_result(result: QueryResult, fmt: str = "table") -> str:
    if fmt == "json":
        records = [{c: (_cell(v) if isinstance(v, (bytes, bytearray, memoryview)) else v)
                    for c, v in zip(result.columns, row)} for row in result.rows]
        return json.dumps({"columns": result.columns, "rows": records, "truncated": result.truncated},
                          default=str, indent=2) + "\n"
    if fmt == "csv":
        buffer = io.StringIO()
        writer = csv.writer(buffer)
        writer.writerow(result.columns)
        writer.writerows([[_cell(v) for v in row] for row in result.rows])
        return buffer.getvalue()
    if fmt != "table":
        raise StoreError(f"unknown format {fmt!r}: use table, csv or json")
    cells = [list(result.columns)] + [[_cell(v) for v in row] for row in result.rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(result.columns))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells]
    if lines:
        lines.insert(1, "  ".join("-" * w for w in widths))
    footer = f"({len(result.rows)} rows{', truncated' if result.truncated else ''})"
    return "\n".join(lines + [footer]) + "\n"
