"""Tabular query results and how they are written out without losing anything.

CSV and JSON carry every float at full precision (Python's shortest round-trip repr), geometry as WKT (CSV) or
GeoJSON (JSON), other binary as hex; every JSON output is one document. Only the table view rounds, and never a
timestamp column. Parquet keeps the database's own types (geometry as WKB).
"""
from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from datetime import date, datetime, time

from urbansg.core.errors import UsageError
from urbansg.core.records import NodeVersion

FORMATS = ("table", "csv", "json", "parquet")
TEXT_FORMATS = ("table", "csv", "json")


@dataclass(frozen=True)
class Geometry:
    """A geometry value read from the store (OGC WKB; PostGIS's EWKB too)."""

    wkb: bytes

    def shape(self):
        import shapely

        return shapely.from_wkb(self.wkb)

    @property
    def wkt(self) -> str:
        import shapely

        return shapely.to_wkt(self.shape(), rounding_precision=-1)

    @property
    def geojson(self) -> dict:
        import shapely

        return json.loads(shapely.to_geojson(self.shape()))


@dataclass(frozen=True)
class QueryResult:
    columns: tuple[str, ...]
    rows: tuple[tuple, ...]
    truncated: bool  # more rows existed than the limit
    revision: int | None = None  # the graph revision the rows reflect (read in the statement's snapshot)


@dataclass(frozen=True)
class NodeQuery:
    """All given filters combine (AND). Distances are 2D (x, y) metres in the world frame."""
    box: tuple[float, float, float, float] | None = None  # min_x, min_y, max_x, max_y
    near: tuple[float, float] | None = None
    radius: float | None = None  # within this distance of ``near``
    k: int | None = None  # the k nearest to ``near``
    near_node: int | None = None  # on or near this road / intersection (any node) ...
    node_distance: float = 0.0  # ... within this distance of it
    layer: str | None = None
    label: str | None = None  # exact label
    text: str | None = None  # open-vocabulary text ...
    min_score: float = 0.5  # ... matching labels with cosine similarity >= this
    revision: int | None = None  # as of this graph revision
    at_time: float | None = None  # as of the newest revision created at or before this time (Unix s)
    limit: int = 1000
    min_revision: int | None = None  # answer from a graph at least this new (a standby waits or says it lags)


@dataclass(frozen=True)
class NodeMatch:
    node: NodeVersion
    distance: float | None  # to ``near``, else to ``near_node``; None without either
    text_score: float | None  # cosine similarity of the label to ``text``


@dataclass(frozen=True)
class FindResult:
    revision: int  # the graph revision the answer is as of
    matches: tuple[NodeMatch, ...]


def is_stamp_column(name: str) -> bool:
    """Columns holding times (Unix seconds): the table view prints them exactly, like CSV and JSON."""
    n = name.lower()
    return n in ("stamp", "t", "time", "timestamp") or n.endswith(("_stamp", "_at", "_time")) \
        or n.startswith(("stamp_", "time_"))


def exact_text(value) -> str:
    """A cell as text that reads back to the same value ('' for NULL)."""
    if value is None:
        return ""
    if isinstance(value, Geometry):
        return value.wkt
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else {"nan": "NaN", "inf": "Infinity", "-inf": "-Infinity"}[repr(value)]
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value).hex()
    if isinstance(value, (datetime, date, time)):
        return value.isoformat()
    if isinstance(value, (dict, list)):
        return json.dumps(value, sort_keys=True, allow_nan=False)
    return str(value)


def _json_value(value):
    """JSON's own types as they are (finite floats exact), geometry as GeoJSON, everything else as exact text."""
    if isinstance(value, Geometry):
        return value.geojson
    if isinstance(value, float) and not math.isfinite(value):
        return exact_text(value)
    if isinstance(value, (str, int, float, bool, list, dict)) or value is None:
        return value
    return exact_text(value)


def _table_text(value, exact: bool) -> str:
    if isinstance(value, float) and not exact and math.isfinite(value):
        text = f"{value:.6f}".rstrip("0").rstrip(".") if 1e-4 <= abs(value) < 1e15 else f"{value:.6g}"
        return "0" if text in ("-0", "") else text
    if isinstance(value, (bytes, bytearray, memoryview)):
        return f"<{len(bytes(value))} bytes>"
    return exact_text(value)


def result_document(result: QueryResult, **extra) -> dict:
    """The JSON document of a result (``extra`` keys go beside columns, rows and truncated)."""
    rows = [{c: _json_value(v) for c, v in zip(result.columns, row)} for row in result.rows]
    return {"columns": list(result.columns), "rows": rows, "truncated": result.truncated, **extra}


def json_text(document: dict) -> str:
    return json.dumps(document, indent=2, allow_nan=False) + "\n"


def format_result(result: QueryResult, fmt: str = "table") -> str:
    """The result as text in one of TEXT_FORMATS."""
    if fmt == "json":
        return json_text(result_document(result))
    if fmt == "csv":
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(result.columns)
        writer.writerows([[exact_text(v) for v in row] for row in result.rows])
        return buffer.getvalue()
    if fmt != "table":
        raise ValueError(f"unknown text format {fmt!r}: use one of {', '.join(TEXT_FORMATS)}")
    exact = [is_stamp_column(c) for c in result.columns]
    cells = [list(result.columns)] + [[_table_text(v, e) for v, e in zip(row, exact)] for row in result.rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(result.columns))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells]
    if lines:
        lines.insert(1, "  ".join("-" * w for w in widths))
    footer = f"({len(result.rows)} rows{', truncated' if result.truncated else ''})"
    return "\n".join(lines + [footer]) + "\n"


def write_parquet(result: QueryResult, path: str) -> None:
    """The result as a Parquet file: the database's types kept, geometry as WKB, NULLs as nulls."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if len(set(result.columns)) != len(result.columns):
        raise UsageError("parquet needs distinct column names: alias the duplicates (SELECT a.x AS ax, ...)")
    columns = {}
    for i, name in enumerate(result.columns):
        values = [row[i].wkb if isinstance(row[i], Geometry) else row[i] for row in result.rows]
        try:
            columns[name] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError):  # mixed types in one column: keep them as exact text
            columns[name] = pa.array([None if v is None else exact_text(v) for v in values], type=pa.string())
    pq.write_table(pa.table(columns), path)


def write_result(result: QueryResult, fmt: str, out: str | None, stdout) -> None:
    """Write ``result`` to ``out`` (a path) or ``stdout``; Parquet always goes to a file."""
    if fmt == "parquet":
        if not out:
            raise UsageError("--format parquet writes a file: give --out FILE")
        write_parquet(result, out)
        return
    write_text(format_result(result, fmt), out, stdout)


def write_text(text: str, out: str | None, stdout) -> None:
    if out:
        with open(out, "w", encoding="utf-8", newline="") as f:
            f.write(text)
    else:
        stdout.write(text)
