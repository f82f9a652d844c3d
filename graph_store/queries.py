"""Store-level reads behind the query API: node search with spatial / semantic / as-of filters pushed into SQL.

Current searches read graph_current_nodes (migration 0005, kept exact by the revision writer: see
graph_store/current_nodes.py), as-of searches graph_node_versions. Each spatial filter becomes a bounding-box
prefilter the database can answer from its layout (PostGIS: a GiST index on ST_Point(x, y), migrations 0004 and
0005; DuckDB: min/max zone maps of x and y, the current table in Hilbert order) plus an exact test on the 2D
(x, y) distance. Distances are planar metres in the world frame, z is ignored.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

import sqlalchemy as sa

from graph_store.columns import BOX_FIELDS
from urbansg.core.records import Box3, NodeVersion
from graph_store.scene_reads import CURRENT_REVISION_SQL, _json, _open_as_of

Point2 = tuple[float, float]


@dataclass(frozen=True)
class NodeSearch:
    """Filters that all apply together (AND); None means 'no such filter'."""
    revision: int | None = None  # as of this graph revision (None: current)
    layer: str | None = None
    label: str | None = None
    labels: tuple[str, ...] | None = None  # any of these labels (the text filter resolved to labels)
    box: tuple[float, float, float, float] | None = None  # min_x, min_y, max_x, max_y
    center: Point2 | None = None  # distance is measured from here when given
    radius: float | None = None
    k: int | None = None  # the k nearest to center
    segment: tuple[Point2, Point2] | None = None  # near a road (a segment) or an intersection (a == b)
    segment_distance: float | None = None
    limit: int = 1000


@dataclass(frozen=True)
class NodeRow:
    node: NodeVersion
    distance: float | None  # to center, or to the segment when only that is given


def _segment_distance_sql(params: dict) -> str:
    """Distance from (x, y) to the segment a-b: project, clamp to [0, 1], measure."""
    (ax, ay), (bx, by) = params.pop("_segment")
    dx, dy = bx - ax, by - ay
    params.update(sax=ax, say=ay, sdx=dx, sdy=dy, sl2=max(dx * dx + dy * dy, 1e-18))
    t = "greatest(0.0, least(1.0, ((v.x - :sax) * :sdx + (v.y - :say) * :sdy) / :sl2))"
    return f"sqrt(power(v.x - :sax - {t} * :sdx, 2) + power(v.y - :say - {t} * :sdy, 2))"


def _envelope(dialect: str, name: str, box: tuple[float, float, float, float], params: dict) -> str:
    x0, y0, x1, y1 = box
    params.update({f"{name}x0": x0, f"{name}y0": y0, f"{name}x1": x1, f"{name}y1": y1})
    if dialect == "postgresql":  # && on the indexed expression: a GiST index scan
        return f"ST_Point(v.x, v.y) && ST_MakeEnvelope(:{name}x0, :{name}y0, :{name}x1, :{name}y1)"
    return f"v.x BETWEEN :{name}x0 AND :{name}x1 AND v.y BETWEEN :{name}y0 AND :{name}y1"


# squares as products: the same IEEE value as power(d, 2), cheaper per row in DuckDB, where the k nearest are a
# top-k over every current node (docs/BENCHMARKS.md, "Peers and floors")
_SQUARED_DISTANCE = "(v.x - :cx) * (v.x - :cx) + (v.y - :cy) * (v.y - :cy)"


def _where(search: NodeSearch, dialect: str, params: dict) -> tuple[list[str], str | None]:
    """SQL conditions on ``v`` and the distance expression (None when there is no reference point or shape).
    ``v`` is graph_current_nodes for current searches (revision None), else graph_node_versions."""
    if search.revision is None:
        where = []  # every row of graph_current_nodes is current
        if search.layer is not None:  # the current table carries the layer: no join, no semi-join
            where.append("v.layer = :layer")
            params["layer"] = search.layer
    else:
        where = ["v.valid_from <= :rev", "(v.valid_to IS NULL OR v.valid_to > :rev)"]
        params["rev"] = search.revision
        if search.layer is not None:  # a semi-join: no join with graph_nodes unless the layer is asked for
            where.append("v.node_id IN (SELECT n.node_id FROM graph_nodes n WHERE n.layer = :layer)")
            params["layer"] = search.layer
    if search.label is not None:
        where.append("v.label = :label")
        params["label"] = search.label
    if search.labels is not None:
        names = [f"lab{i}" for i in range(len(search.labels))]
        params.update(zip(names, search.labels))
        where.append(f"v.label IN ({', '.join(':' + n for n in names)})" if names else "FALSE")
    if search.box is not None:
        where.append(_envelope(dialect, "b", search.box, params))
    distance = None
    if search.center is not None:
        cx, cy = search.center
        params.update(cx=cx, cy=cy)
        distance = f"sqrt({_SQUARED_DISTANCE})"
        if search.radius is not None:
            r = search.radius
            where.append(_envelope(dialect, "r", (cx - r, cy - r, cx + r, cy + r), params))
            where.append(f"{_SQUARED_DISTANCE} <= :r2")
            params["r2"] = r * r
    if search.segment is not None:
        (ax, ay), (bx, by) = search.segment
        d = search.segment_distance
        where.append(_envelope(dialect, "s", (min(ax, bx) - d, min(ay, by) - d, max(ax, bx) + d, max(ay, by) + d), params))
        params["_segment"] = search.segment
        segment_sql = _segment_distance_sql(params)
        where.append(f"{segment_sql} <= :sd")
        params["sd"] = d
        distance = distance or segment_sql
    return where, distance


def _from(search: NodeSearch) -> str:
    return "graph_current_nodes v" if search.revision is None else "graph_node_versions v"


_BOX = ", ".join(f"v.{n}" for n in BOX_FIELDS)
# current rows: layer and kind are in the table; NULL AS valid_to: every row is current. The graph revision comes
# with the rows: the one-row revision is LEFT JOINed with the matching nodes (_CURRENT_FROM), so the statement
# answers it even when no node matches (one statement, one snapshot, also in autocommit)
_CURRENT_SELECT = ("SELECT v.node_id, v.version, v.valid_from, NULL AS valid_to, v.layer, v.kind, v.label, v.x, v.y, "
                   f"v.z, {_BOX}, v.attributes, r.answered_at")
_CURRENT_FROM = (f"({CURRENT_REVISION_SQL.replace(' FROM ', ' AS answered_at FROM ', 1)}) r "
                 "LEFT JOIN graph_current_nodes v ON ")
_AS_OF_SELECT = ("SELECT v.node_id, v.version, v.valid_from, v.valid_to, NULL AS layer, NULL AS kind, v.label, v.x, "
                 f"v.y, v.z, {_BOX}, v.attributes, NULL AS answered_at")
# PostgreSQL: layer and kind joined in by primary key in the same statement (one round trip instead of two)
_AS_OF_SELECT_JOINED = _AS_OF_SELECT.replace("NULL AS layer, NULL AS kind", "n.layer, n.kind")
_NODES_JOIN = " JOIN graph_nodes n ON n.node_id = v.node_id"


_PARAMSTYLE = {"duckdb": "${}", "postgresql": "%({})s"}


@lru_cache(maxsize=256)
def _driver_sql(dialect: str, sql: str) -> str:
    """``sql`` with its :name parameters in the driver's own style, converted once per query shape: the search runs
    on the driver's cursor (_execute), since SQLAlchemy compiles a text() statement again on every call
    (duckdb_engine has no statement cache; docs/BENCHMARKS.md, "Peers and floors")."""
    if "%" in sql or "::" in sql:
        raise ValueError("search SQL must not contain '%' or '::' (driver parameter styles)")
    return re.sub(r":(\w+)", lambda m: _PARAMSTYLE[dialect].format(m.group(1)), sql)


def _execute(conn: sa.Connection, sql: str, params: dict) -> list:
    """The rows of ``sql`` as the driver's tuples, run on the driver cursor of ``conn``'s own connection, inside
    whatever transaction ``conn`` has open (none on DuckDB until a statement through SQLAlchemy begins one: a
    single statement is then its own snapshot, and no BEGIN / ROLLBACK pair is paid for it). SQLAlchemy's
    execution context and result objects cost as much as a third of a DuckDB radius query's time beyond the
    database's own (docs/BENCHMARKS.md, "Peers and floors"). Driver errors surface as SQLAlchemy's wrapped ones,
    as from ``exec_driver_sql``, and a connection the driver reports broken is invalidated (not pooled again)."""
    statement = _driver_sql(conn.dialect.name, sql)
    dbapi_connection = conn.connection
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute(statement, params)
        return cursor.fetchall()
    except conn.dialect.loaded_dbapi.Error as exc:
        broken = conn.dialect.is_disconnect(exc, dbapi_connection, cursor)
        if broken:
            conn.invalidate(exc)
        raise sa.exc.DBAPIError.instance(statement, params, exc, conn.dialect.loaded_dbapi.Error,
                                         connection_invalidated=broken, dialect=conn.dialect) from exc
    finally:
        cursor.close()


def newest_revision(conn: sa.Connection) -> int:
    """The newest graph revision (scene_reads.current_revision) on the driver cursor, as the search runs: what an
    as-of query reads first to tell a past revision from the current graph."""
    return _execute(conn, CURRENT_REVISION_SQL, {})[0][0]


@dataclass(frozen=True)
class SearchResult:
    revision: int | None  # the graph revision a current search saw, rows or none (None for as-of searches)
    rows: list[NodeRow]


def search_nodes(conn: sa.Connection, search: NodeSearch) -> SearchResult:
    """The matching nodes in ONE statement for current searches (graph_current_nodes carries layer and kind, and
    the current graph revision is read in the same statement, also when nothing matches); as-of searches read graph_node_versions, joined
    with graph_nodes on PostgreSQL, and on DuckDB followed by a primary-key lookup of the result nodes' layers
    and kinds (cheaper there than the join)."""
    params: dict = {}
    where, distance = _where(search, conn.dialect.name, params)
    order = "v.node_id"
    nearest_pg = search.k is not None and search.center is not None and conn.dialect.name == "postgresql"
    if search.k is not None and search.center is not None:
        order = (_SQUARED_DISTANCE if not nearest_pg else distance) + ", v.node_id"
    elif distance is not None:
        order = f"{distance}, v.node_id"
    limit = min(search.limit, search.k) if search.k is not None else search.limit
    joined = search.revision is not None and conn.dialect.name == "postgresql"
    select = _CURRENT_SELECT if search.revision is None else _AS_OF_SELECT_JOINED if joined else _AS_OF_SELECT
    dist_col = f", {distance} AS query_distance" if distance else ", NULL AS query_distance"
    where_sql = f" WHERE {' AND '.join(where)}" if where else ""
    prefix = ""
    if nearest_pg:
        prefix, within = _nearest_on_gist(search, where_sql)
        where = [*where, within]
        where_sql = f" WHERE {' AND '.join(where)}"
    if search.revision is None:
        base = f"{prefix}{select}{dist_col} FROM {_CURRENT_FROM}{' AND '.join(where) or 'TRUE'}"
    else:
        base = f"{prefix}{select}{dist_col} FROM {_from(search)}{_NODES_JOIN if joined else ''}{where_sql}"
    rows = None
    if search.k is None:
        # Filters select few rows: fetch up to limit + 1 unordered and sort them here, by the same keys
        # (the distance the database computed, then node id); a sort of every column in DuckDB cost ~0.4 ms
        # of a 3 ms query. Only when the limit truncates does the database order (and cut) the rows.
        params["lim"] = limit + 1
        rows = _execute(conn, f"{base} LIMIT :lim", params)
        if len(rows) <= limit:
            rows.sort(key=(lambda r: (r[_DISTANCE], r[0])) if distance else (lambda r: r[0]))
        else:
            rows = None
    if rows is None:
        params["lim"] = limit
        rows = _execute(conn, f"{base} ORDER BY {order} LIMIT :lim", params)
    if search.revision is None:  # no node matched: the one row is the revision alone (node_id NULL)
        return SearchResult(rows[0][_ANSWERED_AT], [_node_row(r, None) for r in rows if r[0] is not None])
    if joined:
        return SearchResult(None, [_node_row(r, search.revision) for r in rows])
    kinds = _layers_and_kinds(conn, [r[0] for r in rows])
    return SearchResult(None, [_node_row(r, search.revision, kinds) for r in rows])


_ANSWERED_AT, _DISTANCE = 21, 22  # positions in the select lists above
_KNN = "ST_Point(v.x, v.y) <-> ST_Point(:cx, :cy)"


def _nearest_on_gist(search: NodeSearch, where_sql: str) -> tuple[str, str]:
    """PostGIS walks the GiST index in ``<->`` order only when that is the whole ORDER BY: with the node id as a
    tie-break it sorts every row (docs/BENCHMARKS.md, "Peers and floors"). So the k-th distance comes from an index
    walk, and the answer is every row within it (ST_DWithin: the index again; ties at that distance included),
    ordered by distance then node id and cut to k by the caller. Returns the statement's prefix (the k-th distance
    as a CTE) and the condition to add."""
    kth = f"SELECT {_KNN} AS d FROM {_from(search)}{where_sql} ORDER BY {_KNN} LIMIT :lim"
    return (f"WITH kth AS ({kth}) ",
            "ST_DWithin(ST_Point(v.x, v.y), ST_Point(:cx, :cy), (SELECT max(d) FROM kth))")


def _node_row(r, revision: int | None, kinds: dict[int, tuple[str, str]] | None = None) -> NodeRow:
    """A result tuple (the column order of _CURRENT_SELECT / _AS_OF_SELECT) as a NodeRow, without per-column
    name lookups; as of ``revision`` a version that ends later was current (its end is not part of the answer)."""
    node_id = r[0]
    layer, kind = (r[4], r[5]) if kinds is None else kinds[node_id]
    box = None if r[10] is None else Box3((r[10], r[11], r[12]), (r[13], r[14], r[15]), (r[16], r[17], r[18], r[19]))
    version = NodeVersion(node_id, layer, kind, r[1], r[2], r[3], r[6], (r[7], r[8], r[9]), box, _json(r[20]))
    distance = r[_DISTANCE]
    return NodeRow(_open_as_of(version, revision), None if distance is None else float(distance))


def _layers_and_kinds(conn: sa.Connection, node_ids: list[int]) -> dict[int, tuple[str, str]]:
    """A primary-key lookup of the few result nodes (cheaper on DuckDB than joining graph_nodes in the search).
    It may run in a later snapshot than the search (see _execute): graph_nodes is only ever inserted into, and
    every node of an answer as of a revision was written by then, so it reads the same layers and kinds."""
    if not node_ids:
        return {}
    ids = sorted(set(node_ids))
    names = [f"id{i}" for i in range(len(ids))]
    rows = _execute(conn, f"SELECT node_id, layer, kind FROM graph_nodes WHERE node_id IN "
                          f"({', '.join(':' + n for n in names)})", dict(zip(names, ids)))
    return {node_id: (layer, kind) for node_id, layer, kind in rows}


def distinct_labels(conn: sa.Connection, search: NodeSearch) -> list[str]:
    """The labels among the nodes matching ``search`` (its label/k/limit ignored): what the text filter scores."""
    params: dict = {}
    where, _ = _where(NodeSearch(search.revision, search.layer, None, None, search.box, search.center, search.radius,
                                 None, search.segment, search.segment_distance), conn.dialect.name, params)
    where_sql = f" WHERE {' AND '.join(where)}" if where else ""
    rows = conn.execute(sa.text(f"SELECT DISTINCT v.label FROM {_from(search)}{where_sql}"), params).all()
    return sorted(r.label for r in rows)


def node_shape(conn: sa.Connection, node_id: int, revision: int | None) -> tuple[Point2, Point2] | None:
    """A node as a segment: a road from its 'road_from' to its 'road_to' intersection, anything else as its point
    (a == b). None when the node does not exist as of ``revision``."""
    params = {"id": node_id, "rev": revision}
    live = ("{a}.valid_to IS NULL" if revision is None else
            "{a}.valid_from <= :rev AND ({a}.valid_to IS NULL OR {a}.valid_to > :rev)")
    node = conn.execute(sa.text(f"SELECT v.x, v.y FROM graph_node_versions v WHERE v.node_id = :id AND "
                                f"{live.format(a='v')}"), params).first()
    if node is None:
        return None
    ends = conn.execute(sa.text(
        f"SELECT e.kind, v.x, v.y FROM graph_edges e JOIN graph_node_versions v ON v.node_id = e.target "
        f"WHERE e.source = :id AND e.kind IN ('road_from', 'road_to') AND {live.format(a='e')} AND {live.format(a='v')}"),
        params).all()
    by_kind = {r.kind: (float(r.x), float(r.y)) for r in ends}
    if {"road_from", "road_to"} <= by_kind.keys():
        return by_kind["road_from"], by_kind["road_to"]
    point = (float(node.x), float(node.y))
    return point, point
