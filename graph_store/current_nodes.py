"""``graph_current_nodes``: the current scene graph (one row per live node, layer and kind included), kept exact
by the revision writer and re-clustered in Hilbert order of (x, y) by compaction (migration 0005).

The writer replaces a changed node's row in the same transaction as its versions, so the table always equals
the current versions joined with their nodes. New rows go to the end of the table: on DuckDB, whose only
spatial pruning is the min/max statistics (zone maps) of each storage segment, a long unclustered tail makes
every small window scan that tail, so :func:`compact` rewrites the table in Hilbert order (the ingest writer
calls it when idle through ``Store.compact_current_nodes``; ``urbansg db compact`` runs it by hand). Answers
never depend on the physical order, only latency does. PostgreSQL answers from a GiST index and needs no
compaction.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import sqlalchemy as sa

from graph_store.bulk import bulk_insert
from graph_store.scene_reads import CURRENT_REVISION_SQL

TABLE = "graph_current_nodes"
COLUMNS = ("node_id", "version", "valid_from", "layer", "kind", "label", "x", "y", "z", "box_cx", "box_cy", "box_cz",
           "box_sx", "box_sy", "box_sz", "box_qw", "box_qx", "box_qy", "box_qz", "attributes")
# compact when the unclustered tail holds at least this many rows and this share of the table
MIN_TAIL_ROWS = 2_000
MIN_TAIL_SHARE = 0.02


def replace(conn: sa.Connection, ended: Sequence[int], rows: Mapping[str, Sequence]) -> None:
    """Inside the revision's transaction: drop the rows of nodes whose current version ``ended`` (updated, merged
    away, deleted), then insert the new current rows (``rows``: column-wise, every column of :data:`COLUMNS`)."""
    if ended:
        conn.execute(sa.text(f"DELETE FROM {TABLE} WHERE node_id IN :ids")
                     .bindparams(sa.bindparam("ids", expanding=True)), {"ids": list(ended)})
    bulk_insert(conn, TABLE, {name: rows[name] for name in COLUMNS})


def tail_rows(conn: sa.Connection) -> tuple[int, int]:
    """(rows written since the table was last clustered, all rows)."""
    row = conn.execute(sa.text(
        f"SELECT count(*) FILTER (WHERE c.valid_from > l.clustered_revision) AS tail, count(*) AS total "
        f"FROM {TABLE} c, graph_current_layout l")).one()
    return int(row.tail), int(row.total)


def needs_compaction(conn: sa.Connection) -> bool:
    if conn.dialect.name != "duckdb":
        return False
    tail, total = tail_rows(conn)
    return tail >= MIN_TAIL_ROWS and tail >= MIN_TAIL_SHARE * total


def hilbert_order(conn: sa.Connection, alias: str = "") -> str:
    """An ORDER BY expression: the Hilbert index of (x, y) over the table's current extent (DuckDB spatial),
    padded by 1 m so a single point or a line is a valid box."""
    return _hilbert(conn.execute(sa.text(f"SELECT min(x), min(y), max(x), max(y) FROM {TABLE}")).one(), alias)


def _hilbert(extent, alias: str) -> str:
    prefix = f"{alias}." if alias else ""
    if extent[0] is None:
        return f"{prefix}node_id"
    x0, y0, x1, y1 = float(extent[0]) - 1, float(extent[1]) - 1, float(extent[2]) + 1, float(extent[3]) + 1
    return (f"ST_Hilbert({prefix}x, {prefix}y, {{'min_x': {x0!r}, 'min_y': {y0!r}, 'max_x': {x1!r}, "
            f"'max_y': {y1!r}}}::BOX_2D), {prefix}node_id")


def rebuild(conn: sa.Connection) -> int:
    """Replace the table's rows by the current versions (the source of truth), in Hilbert order on DuckDB, in the
    caller's transaction: what migration 0005 does for an existing database, and the repair after versions
    were written by anything but the revision writer (e.g. a bulk load). Returns the rows written."""
    conn.exec_driver_sql(f"DELETE FROM {TABLE}")
    columns = ", ".join(COLUMNS)
    source = ", ".join(f"n.{c}" if c in ("layer", "kind") else f"v.{c}" for c in COLUMNS)
    order = "v.node_id"
    if conn.dialect.name == "duckdb":
        extent = conn.exec_driver_sql("SELECT min(x), min(y), max(x), max(y) FROM graph_node_versions "
                                      "WHERE valid_to IS NULL").one()
        order = _hilbert(extent, "v")
    n = conn.exec_driver_sql(
        f"INSERT INTO {TABLE} ({columns}) SELECT {source} FROM graph_node_versions v "
        f"JOIN graph_nodes n ON n.node_id = v.node_id WHERE v.valid_to IS NULL ORDER BY {order}").rowcount
    _mark_clustered(conn)
    return conn.exec_driver_sql(f"SELECT count(*) FROM {TABLE}").scalar_one() if n is None or n < 0 else int(n)


def compact(conn: sa.Connection) -> int:
    """DuckDB: rewrite the table in Hilbert order, in the caller's transaction (all or nothing). Returns the
    number of rows rewritten (0 on PostgreSQL, where the GiST index makes the order irrelevant)."""
    if conn.dialect.name != "duckdb":
        return 0
    columns = ", ".join(COLUMNS)
    order = hilbert_order(conn)
    # the temporary copy belongs to this transaction: a failure rolls it back with everything else
    conn.exec_driver_sql(f"CREATE TEMP TABLE _current_sorted AS SELECT {columns} FROM {TABLE} ORDER BY {order}")
    n = conn.exec_driver_sql("SELECT count(*) FROM _current_sorted").scalar_one()
    conn.exec_driver_sql(f"DELETE FROM {TABLE}")
    conn.exec_driver_sql(f"INSERT INTO {TABLE} ({columns}) SELECT {columns} FROM _current_sorted")  # keeps the order
    conn.exec_driver_sql("DROP TABLE _current_sorted")
    _mark_clustered(conn)
    return int(n)


def _mark_clustered(conn: sa.Connection) -> None:
    """Everything written up to the current graph revision is now in clustered order."""
    conn.exec_driver_sql(f"UPDATE graph_current_layout SET clustered_revision = ({CURRENT_REVISION_SQL})")
