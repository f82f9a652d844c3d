"""Staging and committing one scene-graph revision: node versions, edges and events.

Every change is a new node version valid from this revision, and an event in the append-only log
naming its cause and the nodes involved. Changes are staged in memory and written in bulk.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace

import sqlalchemy as sa

from graph_store import backends, current_nodes
from graph_store.bulk import bulk_insert
from graph_store.columns import box_columns
from urbansg.core.records import Box3
from graph_store.scene_reads import row_to_version
from urbansg.core.errors import InvariantError, NotFoundError

EVENT_KINDS = frozenset({"create", "update", "merge", "split", "retransform", "delete"})
_ID_BLOCK = 256


@dataclass(frozen=True)
class _Staged:
    layer: str
    kind: str
    version: int
    label: str
    position: tuple[float, float, float]
    box: Box3 | None
    attributes: dict


class GraphRevisionWriter:
    """Obtained from ``Store.graph_revision(...)``; its changes commit when the ``with`` block ends."""

    def __init__(self, conn: sa.Connection, cause_kind: str, cause_ref: str = "", pose_revision: int | None = None):
        self.conn = conn
        self.cause_kind = cause_kind
        self.cause_ref = cause_ref
        self.pose_revision = pose_revision
        self.revision = backends.next_ids(conn, "graph_revision_seq", 1)[0]
        self._created: set[int] = set()
        self._staged: dict[int, _Staged] = {}  # the new current version of every touched node
        self._closed: set[int] = set()  # stored nodes whose current version this revision ends
        self._deleted: set[int] = set()
        self._events: list[tuple[str, list[tuple[int, str]], dict]] = []
        self._new_edges: list[tuple[int, int, int, str, dict]] = []
        self._removed_edges: set[int] = set()
        self._members: dict[int, set[int]] = {}  # node -> its full observation set from this revision on
        self._pools: dict[str, list[int]] = {}

    # -- verbs ---------------------------------------------------------------------------------
    def create_node(self, layer: str, kind: str, *, position, label: str = "", box: Box3 | None = None,
                    attributes: dict | None = None, details: dict | None = None, record_event: bool = True) -> int:
        node_id = self._take_id("graph_node_id_seq")
        self._created.add(node_id)
        self._staged[node_id] = _Staged(layer, kind, 1, label, _xyz(position), box, dict(attributes or {}))
        if record_event:
            self.record_event("create", [(node_id, "subject")], details)
        return node_id

    def update_node(self, node_id: int, *, event_kind: str = "update", details: dict | None = None,
                    record_event: bool = True, **changes) -> None:
        """New version of ``node_id`` with ``changes`` (label, position, box, attributes)."""
        current = self._current(node_id)
        if "position" in changes:
            changes["position"] = _xyz(changes["position"])
        unknown = set(changes) - {"label", "position", "box", "attributes"}
        if unknown:
            raise InvariantError(f"cannot change {sorted(unknown)} of a node")
        version = current.version if node_id in self._created or node_id in self._closed else current.version + 1
        self._staged[node_id] = replace(current, version=version, **changes)
        if node_id not in self._created:
            self._closed.add(node_id)
        if record_event:
            self.record_event(event_kind, [(node_id, "subject")], details)

    def retransform_node(self, node_id: int, *, position, box: Box3 | None = None, details: dict | None = None) -> None:
        changes = {"position": position} if box is None else {"position": position, "box": box}
        self.update_node(node_id, event_kind="retransform", details=details, **changes)

    def delete_node(self, node_id: int, *, details: dict | None = None, record_event: bool = True) -> None:
        if node_id in self._created:
            raise InvariantError(f"node {node_id} was created in this revision; it cannot also be deleted in it")
        self._current(node_id)
        self._staged.pop(node_id, None)
        self._closed.add(node_id)
        self._deleted.add(node_id)
        if record_event:
            self.record_event("delete", [(node_id, "subject")], details)

    def merge_nodes(self, survivor: int, absorbed: list[int], *, details: dict | None = None, **changes) -> None:
        """``absorbed`` nodes end; ``survivor`` continues with ``changes``; one 'merge' event."""
        if survivor in absorbed or not absorbed:
            raise InvariantError("a merge needs a survivor and at least one other node")
        self.update_node(survivor, record_event=False, **changes)
        for node_id in absorbed:
            self.delete_node(node_id, record_event=False)
        self.record_event("merge", [(survivor, "survivor"), *((n, "absorbed") for n in absorbed)], details)

    def split_node(self, node_id: int, parts: list[dict], *, details: dict | None = None) -> list[int]:
        """``node_id`` continues as ``parts[0]``; each further part becomes a new node. Returns the part ids."""
        if len(parts) < 2:
            raise InvariantError("a split needs at least two parts")
        current = self._current(node_id)
        self.update_node(node_id, record_event=False, **parts[0])
        new_ids = [self.create_node(current.layer, current.kind, record_event=False,
                                    **{"position": current.position, "label": current.label, **part})
                   for part in parts[1:]]
        self.record_event("split", [(node_id, "source"), *((n, "part") for n in new_ids)], details)
        return [node_id, *new_ids]

    def set_members(self, node_id: int, obs_ids) -> None:
        """The observations that make up ``node_id`` from this revision on (replaces the previous set)."""
        self._current(node_id)
        self._members[node_id] = {int(o) for o in obs_ids}

    def add_edge(self, source: int, target: int, kind: str, attributes: dict | None = None) -> int:
        for node_id in (source, target):
            self._current(node_id)
        edge_id = self._take_id("graph_edge_id_seq")
        self._new_edges.append((edge_id, source, target, kind, dict(attributes or {})))
        return edge_id

    def remove_edge(self, edge_id: int) -> None:
        self._removed_edges.add(edge_id)

    def record_event(self, kind: str, nodes: list[tuple[int, str]], details: dict | None = None) -> None:
        if kind not in EVENT_KINDS:
            raise InvariantError(f"unknown event kind {kind!r}; one of {sorted(EVENT_KINDS)}")
        self._events.append((kind, list(nodes), dict(details or {})))

    def prefetch(self, node_ids) -> None:
        """Load the current versions of many nodes in one query (for large updates)."""
        wanted = [n for n in set(node_ids) if n not in self._staged]
        if not wanted:
            return
        rows = self.conn.execute(sa.text(
            "SELECT v.*, n.layer, n.kind FROM graph_node_versions v JOIN graph_nodes n USING (node_id) "
            "WHERE v.valid_to IS NULL AND v.node_id IN :ids").bindparams(sa.bindparam("ids", expanding=True)),
            {"ids": wanted}).all()
        for row in rows:
            self._remember(row)

    # -- internals -----------------------------------------------------------------------------
    def _current(self, node_id: int) -> _Staged:
        if node_id in self._deleted:
            raise NotFoundError(f"node {node_id} is deleted in this revision")
        if node_id not in self._staged:
            row = self.conn.execute(sa.text(
                "SELECT v.*, n.layer, n.kind FROM graph_node_versions v JOIN graph_nodes n USING (node_id) "
                "WHERE v.node_id = :id AND v.valid_to IS NULL"), {"id": node_id}).first()
            if row is None:
                raise NotFoundError(f"node {node_id} does not exist or is deleted")
            self._remember(row)
        return self._staged[node_id]

    def _remember(self, row) -> None:
        v = row_to_version(row)
        self._staged[v.node_id] = _Staged(v.layer, v.kind, v.version, v.label, v.position, v.box, v.attributes)

    def _take_id(self, sequence: str) -> int:
        pool = self._pools.setdefault(sequence, [])
        if not pool:
            pool.extend(reversed(backends.next_ids(self.conn, sequence, _ID_BLOCK)))
        return pool.pop()

    def flush(self) -> int:
        """Write everything staged; returns the revision number."""
        conn, rev, now = self.conn, self.revision, time.time()
        conn.execute(sa.text("INSERT INTO graph_revisions (revision, created_at, cause_kind, cause_ref, pose_revision) "
                             "VALUES (:r, :t, :k, :ref, :p)"),
                     {"r": rev, "t": now, "k": self.cause_kind, "ref": self.cause_ref, "p": self.pose_revision})
        created = sorted(self._created)
        bulk_insert(conn, "graph_nodes", {
            "node_id": created, "layer": [self._staged[n].layer for n in created],
            "kind": [self._staged[n].kind for n in created], "created_revision": [rev] * len(created)})
        self._close_versions(sorted(self._closed))
        self._insert_versions()
        self._write_edges()
        self._write_members()
        self._write_events(now)
        return rev

    def _close_versions(self, node_ids: list[int]) -> None:
        if node_ids:
            self.conn.execute(sa.text("UPDATE graph_node_versions SET valid_to = :r "
                                      "WHERE valid_to IS NULL AND node_id IN :ids")
                              .bindparams(sa.bindparam("ids", expanding=True)), {"r": self.revision, "ids": node_ids})

    def _insert_versions(self) -> None:
        """The new versions, and the same rows (with layer and kind) in graph_current_nodes, whose rows of every
        node this revision ends (updated, merged away, deleted) are replaced in the same transaction."""
        ids = sorted(n for n in self._staged if n in self._created or (n in self._closed and n not in self._deleted))
        staged = [self._staged[n] for n in ids]
        rows = {
            "node_id": ids, "version": [s.version for s in staged], "valid_from": [self.revision] * len(ids),
            "label": [s.label for s in staged], "x": [s.position[0] for s in staged],
            "y": [s.position[1] for s in staged], "z": [s.position[2] for s in staged],
            **box_columns([s.box for s in staged]), "attributes": [json.dumps(s.attributes) for s in staged]}
        bulk_insert(self.conn, "graph_node_versions", rows)
        current_nodes.replace(self.conn, sorted(self._closed), {
            **rows, "layer": [s.layer for s in staged], "kind": [s.kind for s in staged]})

    def _write_edges(self) -> None:
        removed, deleted = sorted(self._removed_edges), sorted(self._deleted)
        if removed or deleted:
            self.conn.execute(sa.text(
                "UPDATE graph_edges SET valid_to = :r WHERE valid_to IS NULL AND "
                "(edge_id IN :edges OR source IN :nodes OR target IN :nodes)").bindparams(
                sa.bindparam("edges", expanding=True), sa.bindparam("nodes", expanding=True)),
                {"r": self.revision, "edges": removed or [-1], "nodes": deleted or [-1]})
        edges = [e for e in self._new_edges if e[1] not in self._deleted and e[2] not in self._deleted]
        bulk_insert(self.conn, "graph_edges", {
            "edge_id": [e[0] for e in edges], "source": [e[1] for e in edges], "target": [e[2] for e in edges],
            "kind": [e[3] for e in edges], "valid_from": [self.revision] * len(edges),
            "attributes": [json.dumps(e[4]) for e in edges]})

    def _write_members(self) -> None:
        """Close memberships that end here (changed sets, deleted nodes), insert the new ones."""
        changed = sorted(set(self._members) | self._deleted)
        if not changed:
            return
        rows = self.conn.execute(sa.text(
            "SELECT node_id, obs_id FROM graph_node_observations WHERE valid_to IS NULL AND node_id IN :ids")
            .bindparams(sa.bindparam("ids", expanding=True)), {"ids": changed}).all()
        stored: dict[int, set[int]] = {}
        for row in rows:
            stored.setdefault(row.node_id, set()).add(row.obs_id)
        ending = [(n, o) for n in changed for o in stored.get(n, set()) - self._members.get(n, set())]
        starting = [(n, o) for n, members in self._members.items() for o in sorted(members - stored.get(n, set()))]
        for node_id in sorted({n for n, _ in ending}):
            self.conn.execute(sa.text(
                "UPDATE graph_node_observations SET valid_to = :r WHERE valid_to IS NULL AND node_id = :n "
                "AND obs_id IN :obs").bindparams(sa.bindparam("obs", expanding=True)),
                {"r": self.revision, "n": node_id, "obs": sorted(o for n, o in ending if n == node_id)})
        bulk_insert(self.conn, "graph_node_observations", {
            "node_id": [n for n, _ in starting], "obs_id": [o for _, o in starting],
            "valid_from": [self.revision] * len(starting)})

    def _write_events(self, now: float) -> None:
        ids = backends.next_ids(self.conn, "graph_event_id_seq", len(self._events))
        duck = self.conn.dialect.name == "duckdb"
        bulk_insert(self.conn, "graph_events", {
            "event_id": ids, "revision": [self.revision] * len(ids), "kind": [e[0] for e in self._events],
            "cause_kind": [self.cause_kind] * len(ids), "cause_ref": [self.cause_ref] * len(ids),
            "created_at": [now] * len(ids), "details": [json.dumps(e[2], sort_keys=True) for e in self._events]},
            extra_sql={"row_hash": backends.EVENT_ROW_HASH_SQL} if duck else None)
        links = sorted({(eid, node_id, role) for eid, e in zip(ids, self._events) for node_id, role in e[1]})
        link_columns = {"event_id": [l[0] for l in links], "node_id": [l[1] for l in links], "role": [l[2] for l in links]}
        bulk_insert(self.conn, "graph_event_nodes", link_columns)
        if duck and ids:  # the foreign-key guards that make DuckDB refuse UPDATE/DELETE of the log
            self.conn.execute(sa.text("INSERT INTO graph_event_guard SELECT event_id, row_hash FROM graph_events "
                                      "WHERE revision = :r"), {"r": self.revision})
            self.conn.execute(sa.text("INSERT INTO graph_event_nodes_guard SELECT l.event_id, l.node_id, l.role "
                                      "FROM graph_event_nodes l JOIN graph_events e USING (event_id) "
                                      "WHERE e.revision = :r"), {"r": self.revision})


def _xyz(position) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in position)
    return (x, y, z)
