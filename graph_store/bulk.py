"""Bulk inserts through each backend's fast path: Arrow on DuckDB, COPY on PostgreSQL.

Row-by-row ``executemany`` is ~1000x slower on DuckDB (see docs/BENCHMARKS.md), so every
multi-row write in the store goes through ``bulk_insert``.
"""
from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

import pyarrow as pa
import sqlalchemy as sa

_names = itertools.count()
# psycopg's binary dumpers wrap what does not fit (2^31 into int4 arrives as -2^31): check these ranges first
_PG_INT_RANGES = {"int2": (-(1 << 15), (1 << 15) - 1), "int4": (-(1 << 31), (1 << 31) - 1)}


def bulk_insert(conn: sa.Connection, table: str, columns: Mapping[str, Sequence], extra_sql: Mapping[str, str] | None = None) -> int:
    """Insert the column-wise ``columns`` into ``table`` within the connection's transaction.

    ``extra_sql`` adds columns computed in SQL from the inserted ones (DuckDB only, e.g. a row hash).
    Returns the number of rows inserted.
    """
    lengths = {len(values) for values in columns.values()}
    if len(lengths) != 1:
        raise ValueError(f"columns of unequal length for {table}: {sorted(lengths)}")
    n_rows = lengths.pop()
    if n_rows == 0:
        return 0
    if conn.dialect.name == "duckdb":
        _duckdb_insert(conn, table, columns, extra_sql or {})
    else:
        if extra_sql:
            raise ValueError("computed columns are a DuckDB-only feature of bulk_insert")
        _postgres_copy(conn, table, columns)
    return n_rows


def _duckdb_insert(conn: sa.Connection, table: str, columns: Mapping[str, Sequence], extra_sql: Mapping[str, str]) -> None:
    raw = conn.connection.driver_connection
    view = f"_bulk_{table}_{next(_names)}"
    names = list(columns)
    raw.register(view, pa.table({name: list(values) if not isinstance(values, pa.Array) else values
                                 for name, values in columns.items()}))
    try:
        target = ", ".join([*names, *extra_sql])
        source = ", ".join([*names, *extra_sql.values()])
        raw.execute(f"INSERT INTO {table} ({target}) SELECT {source} FROM {view}")
    finally:
        raw.unregister(view)


def _postgres_copy(conn: sa.Connection, table: str, columns: Mapping[str, Sequence]) -> None:
    """Binary COPY: bytea goes over as raw bytes, not hex text (3x less to parse for a scan)."""
    raw = conn.connection.driver_connection
    names = list(columns)
    types = _postgres_column_types(conn, table)
    for name in names:
        _check_pg_int_range(table, name, types[name], columns[name])
    with raw.cursor() as cursor:
        with cursor.copy(f"COPY {table} ({', '.join(names)}) FROM STDIN (FORMAT BINARY)") as copy:
            copy.set_types([types[name] for name in names])
            for row in zip(*columns.values()):
                copy.write_row(row)


def _check_pg_int_range(table: str, name: str, udt: str, values: Sequence) -> None:
    if udt not in _PG_INT_RANGES:
        return
    present = [v for v in values if v is not None]
    low, high = _PG_INT_RANGES[udt]
    if present and not (low <= min(present) and max(present) <= high):
        bad = next(v for v in present if not low <= v <= high)
        # what PostgreSQL itself raises for an out-of-range integer in text form (SQLSTATE 22003)
        import psycopg  # only PostgreSQL stores come here (the [postgres] extra)

        raise psycopg.errors.NumericValueOutOfRange(f"value {bad} is out of range for type {udt} "
                                                    f"(column {table}.{name})")


_PG_TYPES: dict[tuple[str, str], dict[str, str]] = {}


def _postgres_column_types(conn: sa.Connection, table: str) -> dict[str, str]:
    key = (str(conn.engine.url), table)
    if key not in _PG_TYPES:
        rows = conn.execute(sa.text("SELECT column_name, udt_name FROM information_schema.columns "
                                    "WHERE table_schema = current_schema() AND table_name = :t"), {"t": table}).all()
        # json's binary wire format is its text: send our JSON strings as text, or psycopg would quote them again
        _PG_TYPES[key] = {r.column_name: "text" if r.udt_name == "json" else r.udt_name for r in rows}
    return _PG_TYPES[key]
