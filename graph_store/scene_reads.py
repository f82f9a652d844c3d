"""Reading the versioned scene graph: now, as of a revision, a node's history, events between revisions."""
from __future__ import annotations

import json
from dataclasses import replace

import sqlalchemy as sa

from urbansg.core.records import Box3, EdgeVersion, GraphDiff, GraphEvent, GraphRevisionInfo, NodeHistory, NodeVersion
from urbansg.core.errors import NotFoundError
from urbansg.core.scene import layer_of

_NODE_SELECT = "SELECT v.*, n.layer, n.kind FROM graph_node_versions v JOIN graph_nodes n USING (node_id)"


def _as_of_clause(alias: str, revision: int | None) -> str:
    if revision is None:
        return f"{alias}.valid_to IS NULL"
    return f"{alias}.valid_from <= :rev AND ({alias}.valid_to IS NULL OR {alias}.valid_to > :rev)"


def _json(value) -> dict:
    if value is None:
        return {}
    return value if isinstance(value, (dict, list)) else json.loads(value)


def row_to_version(row) -> NodeVersion:
    m = row._mapping
    box = None
    if m["box_cx"] is not None:
        box = Box3((m["box_cx"], m["box_cy"], m["box_cz"]), (m["box_sx"], m["box_sy"], m["box_sz"]),
                   (m["box_qw"], m["box_qx"], m["box_qy"], m["box_qz"]))
    return NodeVersion(m["node_id"], layer_of(m["layer"]), m["kind"], m["version"], m["valid_from"], m["valid_to"], m["label"],
                       (m["x"], m["y"], m["z"]), box, _json(m["attributes"]))


CURRENT_REVISION_SQL = "SELECT coalesce(max(revision), 0) FROM graph_revisions"


def current_revision(conn: sa.Connection) -> int:
    return conn.execute(sa.text(CURRENT_REVISION_SQL)).scalar_one()


def nodes_as_of(conn: sa.Connection, revision: int | None = None, layer: str | None = None) -> list[NodeVersion]:
    where = _as_of_clause("v", revision) + (" AND n.layer = :layer" if layer else "")
    rows = conn.execute(sa.text(f"{_NODE_SELECT} WHERE {where} ORDER BY v.node_id"),
                        {"rev": revision, "layer": layer}).all()
    return [_open_as_of(row_to_version(r), revision) for r in rows]


def _open_as_of(version, revision: int | None):
    """As of R a version that ends after R was current: its future end is not part of the answer."""
    if revision is not None and version.valid_to is not None and version.valid_to > revision:
        return replace(version, valid_to=None)
    return version


def edges_as_of(conn: sa.Connection, revision: int | None = None) -> list[EdgeVersion]:
    rows = conn.execute(sa.text(f"SELECT * FROM graph_edges e WHERE {_as_of_clause('e', revision)} ORDER BY edge_id"),
                        {"rev": revision}).all()
    return [_open_as_of(EdgeVersion(r.edge_id, r.source, r.target, r.kind, r.valid_from, r.valid_to,
                                    _json(r.attributes)), revision) for r in rows]


def _events(conn: sa.Connection, where: str, params: dict, link_where: str | None = None) -> list[GraphEvent]:
    """Events matching ``where`` with their node links. The links are read for the events' id range, or with
    ``link_where`` (a condition on ``event_id``) when the events are sparse in the log, e.g. one node's."""
    rows = conn.execute(sa.text(
        "SELECT e.event_id, e.revision, e.kind, e.cause_kind, e.cause_ref, e.created_at, e.details "
        f"FROM graph_events e WHERE {where} ORDER BY e.event_id"), params).all()
    if not rows:
        return []
    if link_where is None:
        link_where, params = "event_id BETWEEN :lo AND :hi", {"lo": rows[0].event_id, "hi": rows[-1].event_id}
    links = conn.execute(sa.text(
        f"SELECT event_id, node_id, role FROM graph_event_nodes WHERE {link_where} "
        "ORDER BY event_id, role, node_id"), params).all()
    by_event: dict[int, list[tuple[int, str]]] = {}
    for link in links:
        by_event.setdefault(link.event_id, []).append((link.node_id, link.role))
    return [GraphEvent(r.event_id, r.revision, r.kind, r.cause_kind, r.cause_ref, r.created_at,
                       tuple(by_event.get(r.event_id, ())), _json(r.details)) for r in rows]


def events_between(conn: sa.Connection, since: int = 0, until: int | None = None) -> list[GraphEvent]:
    where = "e.revision > :since" + ("" if until is None else " AND e.revision <= :until")
    return _events(conn, where, {"since": since, "until": until})


def node_history(conn: sa.Connection, node_id: int) -> NodeHistory:
    rows = conn.execute(sa.text(f"{_NODE_SELECT} WHERE v.node_id = :id ORDER BY v.version"), {"id": node_id}).all()
    if not rows:
        raise NotFoundError(f"no node {node_id}")
    of_node = "event_id IN (SELECT event_id FROM graph_event_nodes WHERE node_id = :id)"
    events = _events(conn, "e." + of_node, {"id": node_id}, link_where=of_node)
    return NodeHistory(node_id, tuple(row_to_version(r) for r in rows), tuple(events))


def revisions(conn: sa.Connection) -> list[GraphRevisionInfo]:
    rows = conn.execute(sa.text("SELECT * FROM graph_revisions ORDER BY revision")).all()
    return [GraphRevisionInfo(r.revision, r.created_at, r.cause_kind, r.cause_ref, r.pose_revision) for r in rows]


def revision_at_time(conn: sa.Connection, t: float) -> int:
    """The newest graph revision created at or before ``t`` (0 when none)."""
    return conn.execute(sa.text("SELECT coalesce(max(revision), 0) FROM graph_revisions WHERE created_at <= :t"),
                        {"t": t}).scalar_one()


def members_as_of(conn: sa.Connection, node_id: int, revision: int | None = None) -> set[int]:
    """The observation ids making up ``node_id`` now, or as of a revision."""
    rows = conn.execute(sa.text(f"SELECT obs_id FROM graph_node_observations m WHERE m.node_id = :n AND "
                                f"{_as_of_clause('m', revision)}"), {"n": node_id, "rev": revision}).all()
    return {r.obs_id for r in rows}


def diff_between(conn: sa.Connection, r1: int, r2: int) -> GraphDiff:
    """Nodes added, removed and changed from revision ``r1`` to ``r2`` (r1 < r2), with the events between."""
    before = {n.node_id: n for n in nodes_as_of(conn, r1)}
    after = {n.node_id: n for n in nodes_as_of(conn, r2)}
    changed = tuple((before[i], after[i]) for i in sorted(before.keys() & after.keys())
                    if before[i].version != after[i].version)
    return GraphDiff(r1, r2, tuple(after[i] for i in sorted(after.keys() - before.keys())),
                     tuple(before[i] for i in sorted(before.keys() - after.keys())), changed,
                     tuple(events_between(conn, r1, r2)))
