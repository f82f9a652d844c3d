"""The store: one interface over DuckDB (embedded default) and PostgreSQL (scale-out).

Everything is plain SQL through SQLAlchemy Core; the two backends differ only in the hooks of
``graph_store.backends`` (bulk-insert fast paths, id allocation, read-only sessions).
Writes from one process are serialised by a lock: ingest and the scene-graph builder are the
single writers of their tables (DuckDB allows one writing process anyway).
"""
from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Iterable, Sequence
from contextlib import contextmanager
from pathlib import Path

import sqlalchemy as sa

from graph_store import backends
from graph_store.bulk import bulk_insert
from graph_store.columns import POSE_FIELDS, box_columns, pose_columns, pose_from_row
from graph_store.engine import create_store_engine, dialect_of, duckdb_path, normalise_url
from graph_store.migrate import require_head
from graph_store.notify import Broadcast, notify
from graph_store.worker_lock import advisory_key
from urbansg.core.records import (
    AgentRecord, AgentTransformRecord, KeyframePoseRecord, KeyframeRecord, ObservationBatchRecord,
    PoseRevisionRecord, WriteOutcome, WriteStatus,
)
from graph_store import current_nodes, queries, scene_reads
from graph_store.scene_writer import GraphRevisionWriter
from urbansg.core.errors import NotFoundError, StoreError

log = logging.getLogger(__name__)


def _expanding(name: str) -> sa.BindParameter:
    return sa.bindparam(name, expanding=True)


class Store:
    """Open with :func:`open_store`. Thread-safe; writes are serialised within the process."""

    def __init__(self, url: str, engine: sa.Engine):
        self.url = normalise_url(url)
        self.dialect = dialect_of(url)
        self.engine = engine
        self._write_lock = threading.Lock()
        self._user_sql = None
        self._broadcasts: dict[str, Broadcast] = {}
        self._broadcasts_lock = threading.Lock()

    # -- lifecycle ---------------------------------------------------------------------------
    def close(self) -> None:
        for broadcast in self._broadcasts.values():
            broadcast.close()
        if self._user_sql is not None:
            self._user_sql.close()
        self.engine.dispose()

    def changes(self, channel: str) -> Broadcast:
        """The shared wake-up of ``channel`` ('pose_revisions', 'graph_revisions', 'ingest'; graph_store.notify)."""
        with self._broadcasts_lock:
            if channel not in self._broadcasts:
                self._broadcasts[channel] = Broadcast(self, channel)
            return self._broadcasts[channel]

    def confine_for_serving(self, duckdb_memory_limit: str) -> None:
        """Before serving untrusted callers: DuckDB loses file access and settings changes, and gets a memory cap.
        PostgreSQL needs nothing here: user SQL logs in as its own role (graph_store.user_sql)."""
        if self.dialect == "duckdb":
            from graph_store.engine import confine_duckdb

            confine_duckdb(self.engine, duckdb_memory_limit)

    def user_sql(self, reader_url: str | None = None):
        """The confined runner of analysts' SQL (graph_store.user_sql); ``reader_url`` only matters the first time."""
        from graph_store.user_sql import UserSql

        with self._write_lock:
            if self._user_sql is None:
                self._user_sql = UserSql(self, reader_url)
            return self._user_sql

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextmanager
    def write(self):
        """One write transaction (serialised within the process)."""
        with self._write_lock:
            self._refuse_read_only_file_system()
            with self.engine.begin() as conn:
                yield conn

    def _refuse_read_only_file_system(self) -> None:
        """DuckDB 1.5 aborts the whole process when a failed commit cannot truncate its WAL on a read-only file
        system (std::terminate from a destructor: nothing to catch). Looking first (one statvfs) keeps writes away
        from such a file system; a resend succeeds once it is writable again."""
        path = duckdb_path(self.url) if self.dialect == "duckdb" else None
        if path is not None and os.statvfs(os.path.dirname(os.path.abspath(path))).f_flag & os.ST_RDONLY:
            raise StoreError(f"the file system of {path} is read-only: nothing can be written until it is "
                             "writable again (resend then)")

    @contextmanager
    def read(self):
        """A connection for reads. PostgreSQL: in autocommit - under its READ COMMITTED default every statement
        takes a fresh snapshot anyway, and this saves the BEGIN and ROLLBACK round trips of a transaction around
        them (a 50 m radius query costs about three round trips). DuckDB: one snapshot transaction."""
        with self.engine.connect() as conn:
            if self.dialect == "postgresql":
                conn = conn.execution_options(isolation_level="AUTOCOMMIT")
            yield conn

    def checkpoint(self, min_wal_bytes: int = 64 << 20) -> bool:
        """DuckDB: fold the write-ahead log into the database file once it exceeds ``min_wal_bytes``.

        Called by the ingest writer when it is idle, so checkpoints do not stall bursts of writes.
        PostgreSQL checkpoints by itself; returns whether a checkpoint ran.
        """
        path = duckdb_path(self.url) if self.dialect == "duckdb" else None
        wal = Path(f"{path}.wal") if path else None
        if wal is None or not wal.exists() or wal.stat().st_size < min_wal_bytes:
            return False
        with self.write() as conn:
            conn.exec_driver_sql("CHECKPOINT")
        return True

    def compact_current_nodes(self, force: bool = False) -> int:
        """Re-cluster ``graph_current_nodes`` in Hilbert order of (x, y) (DuckDB; see graph_store/current_nodes.py)
        when its unclustered tail has grown (or always with ``force``), in one transaction, then checkpoint so
        the rewritten row groups replace the old ones on disk. Returns the rows rewritten (0: nothing to do, or
        PostgreSQL, whose GiST index does not need it). Only speed depends on it, never an answer."""
        if self.dialect != "duckdb":
            return 0
        with self.write() as conn:
            if not (force or current_nodes.needs_compaction(conn)):
                return 0
            n = current_nodes.compact(conn)
        self._checkpoint_now()
        return n

    def _checkpoint_now(self) -> None:
        """Best effort: DuckDB refuses to checkpoint while another write transaction is open (it checkpoints by
        itself later); the rewrite itself is committed either way."""
        try:
            self.checkpoint(min_wal_bytes=0)
        except sa.exc.OperationalError as exc:
            log.info("checkpoint after rewriting graph_current_nodes deferred: %s", str(exc).splitlines()[0])

    def rebuild_current_nodes(self) -> int:
        """Rebuild ``graph_current_nodes`` from the current versions (one transaction), e.g. after versions were
        bulk-loaded by other means than the revision writer; then checkpoint (DuckDB). Returns the rows."""
        with self.write() as conn:
            n = current_nodes.rebuild(conn)
        if self.dialect == "duckdb":
            self._checkpoint_now()
        return n

    def current_nodes_tail(self) -> tuple[int, int]:
        """(rows of graph_current_nodes written since it was last clustered, all its rows)."""
        with self.read() as conn:
            return current_nodes.tail_rows(conn)

    # -- agents ------------------------------------------------------------------------------
    def register_agent(self, agent_id: str, description: str = "") -> AgentRecord:
        with self.write() as conn:
            row = conn.execute(sa.text("SELECT description, registered_at FROM agents WHERE agent_id = :a"),
                               {"a": agent_id}).first()
            created = row is None
            if created:
                now = time.time()
                conn.execute(sa.text("INSERT INTO agents (agent_id, description, registered_at) VALUES (:a, :d, :t)"),
                             {"a": agent_id, "d": description, "t": now})
            elif description and description != row.description:
                conn.execute(sa.text("UPDATE agents SET description = :d WHERE agent_id = :a"),
                             {"a": agent_id, "d": description})
        agent = self.get_agent(agent_id)
        return AgentRecord(agent.agent_id, agent.description, agent.registered_at, created, agent.last_keyframe_seq)

    def get_agent(self, agent_id: str) -> AgentRecord | None:
        with self.read() as conn:
            row = conn.execute(sa.text(
                "SELECT a.agent_id, a.description, a.registered_at, "
                "(SELECT max(seq) FROM keyframes k WHERE k.agent_id = a.agent_id) AS last_seq "
                "FROM agents a WHERE a.agent_id = :a"), {"a": agent_id}).first()
        if row is None:
            return None
        return AgentRecord(row.agent_id, row.description, row.registered_at, False, row.last_seq)

    def list_agents(self) -> list[AgentRecord]:
        with self.read() as conn:
            rows = conn.execute(sa.text("SELECT agent_id FROM agents ORDER BY agent_id")).all()
        return [self.get_agent(r.agent_id) for r in rows]

    # -- ingest ------------------------------------------------------------------------------
    def write_ingest(self, items: Sequence[KeyframeRecord | ObservationBatchRecord]) -> list[WriteOutcome]:
        """Store keyframes and observation batches in ONE transaction; one outcome per item.

        Rejected items (unknown agent, conflict, missing keyframe) write nothing; accepted ones all
        commit together, or none do if the transaction fails (the caller may then retry singly).
        """
        with self.write() as conn:
            outcomes = _IngestPlan(conn, items).execute()
            if any(o.status is WriteStatus.STORED for o in outcomes):
                notify(conn, "ingest")  # delivered at commit: the workers wake for it
            return outcomes

    def keyframe_counts(self) -> dict[str, int]:
        with self.read() as conn:
            rows = conn.execute(sa.text("SELECT agent_id, count(*) AS n FROM keyframes GROUP BY agent_id")).all()
        return {r.agent_id: r.n for r in rows}

    def keyframes_after(self, arrival: int = 0, limit: int = 100, with_scans: bool = True) -> list[KeyframeRecord]:
        """Keyframes in arrival order, after the given arrival number (what the SLAM worker consumes)."""
        scan_cols = "scan_xyzi, scan_labels" if with_scans else "NULL AS scan_xyzi, NULL AS scan_labels"
        pose_cols = ", ".join(f"odom_{n}" for n in POSE_FIELDS)
        with self.read() as conn:
            rows = conn.execute(sa.text(
                f"SELECT agent_id, seq, arrival, stamp, n_points, content_hash, {pose_cols}, {scan_cols} "
                "FROM keyframes WHERE arrival > :after ORDER BY arrival LIMIT :limit"),
                {"after": arrival, "limit": limit}).all()
        return [KeyframeRecord(r.agent_id, r.seq, r.stamp, pose_from_row(r, "odom"), r.n_points,
                               bytes(r.scan_xyzi) if r.scan_xyzi is not None else b"",
                               bytes(r.scan_labels) if r.scan_labels is not None else None,
                               r.content_hash, r.arrival) for r in rows]

    def get_keyframe(self, agent_id: str, seq: int) -> KeyframeRecord:
        pose_cols = ", ".join(f"odom_{n}" for n in POSE_FIELDS)
        with self.read() as conn:
            r = conn.execute(sa.text(
                f"SELECT agent_id, seq, arrival, stamp, n_points, content_hash, {pose_cols}, scan_xyzi, scan_labels "
                "FROM keyframes WHERE agent_id = :a AND seq = :s"), {"a": agent_id, "s": seq}).first()
        if r is None:
            raise NotFoundError(f"no keyframe {seq} of agent {agent_id!r}")
        return KeyframeRecord(r.agent_id, r.seq, r.stamp, pose_from_row(r, "odom"), r.n_points, bytes(r.scan_xyzi),
                              bytes(r.scan_labels) if r.scan_labels is not None else None, r.content_hash, r.arrival)

    def count_rows(self, table: str) -> int:
        if table not in backends.KNOWN_TABLES:
            raise StoreError(f"unknown table {table!r}")
        with self.read() as conn:
            return conn.execute(sa.text(f"SELECT count(*) FROM {table}")).scalar_one()

    # -- pose-graph revisions (written by the SLAM worker) -------------------------------------
    def write_pose_revision(self, cause: str, agents: Sequence[AgentTransformRecord],
                            keyframes: Sequence[KeyframePoseRecord], diagnostics: dict | None = None) -> int:
        with self.write() as conn:
            return insert_pose_revision(conn, cause, agents, keyframes, diagnostics or {})

    def pose_revisions_after(self, after: int = 0, agent_ids: Iterable[str] | None = None,
                             limit: int = 100) -> list[PoseRevisionRecord]:
        with self.read() as conn:
            heads = conn.execute(sa.text("SELECT revision, created_at, cause, diagnostics FROM pose_revisions "
                                         "WHERE revision > :after ORDER BY revision LIMIT :limit"),
                                 {"after": after, "limit": limit}).all()
            return [self._pose_revision(conn, h, agent_ids) for h in heads]

    def latest_pose_revision(self, agent_ids: Iterable[str] | None = None) -> PoseRevisionRecord | None:
        with self.read() as conn:
            head = conn.execute(sa.text("SELECT revision, created_at, cause, diagnostics FROM pose_revisions "
                                        "ORDER BY revision DESC LIMIT 1")).first()
            return None if head is None else self._pose_revision(conn, head, agent_ids)

    @staticmethod
    def _pose_revision(conn, head, agent_ids) -> PoseRevisionRecord:
        wanted = set(agent_ids or ())
        agent_rows = conn.execute(sa.text("SELECT * FROM pose_revision_agents WHERE revision = :r ORDER BY agent_id"),
                                  {"r": head.revision}).all()
        kf_rows = conn.execute(sa.text("SELECT * FROM keyframe_poses WHERE revision = :r ORDER BY agent_id, seq"),
                               {"r": head.revision}).all()
        keep = (lambda a: a in wanted) if wanted else (lambda a: True)
        diagnostics = head.diagnostics if isinstance(head.diagnostics, dict) else json.loads(head.diagnostics or "{}")
        return PoseRevisionRecord(
            head.revision, head.created_at, head.cause,
            tuple(AgentTransformRecord(r.agent_id, r.map_id, pose_from_row(r, "world_odom"))
                  for r in agent_rows if keep(r.agent_id)),
            tuple(KeyframePoseRecord(r.agent_id, r.seq, pose_from_row(r, "world")) for r in kf_rows if keep(r.agent_id)),
            diagnostics)

    # -- scene graph -------------------------------------------------------------------------
    @contextmanager
    def graph_revision(self, cause_kind: str, cause_ref: str = "", pose_revision: int | None = None):
        """A new scene-graph revision: stage changes on the yielded writer; all commit together."""
        with self.write() as conn:
            writer = GraphRevisionWriter(conn, cause_kind, cause_ref, pose_revision)
            yield writer
            writer.flush()

    def current_graph_revision(self) -> int:
        with self.read() as conn:
            return queries.newest_revision(conn)  # on the driver cursor, as the node search runs

    def nodes_as_of(self, revision: int | None = None, layer: str | None = None):
        with self.read() as conn:
            return scene_reads.nodes_as_of(conn, revision, layer)

    def edges_as_of(self, revision: int | None = None):
        with self.read() as conn:
            return scene_reads.edges_as_of(conn, revision)

    def node_history(self, node_id: int):
        with self.read() as conn:
            return scene_reads.node_history(conn, node_id)

    def events(self, since_revision: int = 0, until_revision: int | None = None):
        with self.read() as conn:
            return scene_reads.events_between(conn, since_revision, until_revision)

    def node_members(self, node_id: int, revision: int | None = None) -> set[int]:
        with self.read() as conn:
            return scene_reads.members_as_of(conn, node_id, revision)

    def diff(self, from_revision: int, to_revision: int):
        """A GraphDiff: nodes added, removed, changed between two revisions, and the events that did it."""
        with self.read() as conn:
            return scene_reads.diff_between(conn, from_revision, to_revision)

    def graph_revisions(self):
        with self.read() as conn:
            return scene_reads.revisions(conn)

    def revision_at_time(self, t: float) -> int:
        with self.read() as conn:
            return scene_reads.revision_at_time(conn, t)

    def replay_state(self):
        """A ReplayState: primary or hot standby, the newest graph revision here, and the standby's lag."""
        from graph_store.replica import replay_state

        with self.read() as conn:
            return replay_state(conn)


def insert_pose_revision(conn: sa.Connection, cause: str, agents: Sequence[AgentTransformRecord],
                         keyframes: Sequence[KeyframePoseRecord], diagnostics: dict) -> int:
    """A new pose revision inside the caller's transaction (the SLAM worker adds its own rows to it)."""
    revision = backends.next_ids(conn, "pose_revision_seq", 1)[0]
    conn.execute(sa.text("INSERT INTO pose_revisions (revision, created_at, cause, diagnostics) VALUES (:r, :t, :c, :d)"),
                 {"r": revision, "t": time.time(), "c": cause, "d": json.dumps(diagnostics)})
    bulk_insert(conn, "pose_revision_agents", {
        "revision": [revision] * len(agents), "agent_id": [a.agent_id for a in agents],
        "map_id": [a.map_id for a in agents], **pose_columns("world_odom", [a.T_world_odom for a in agents])})
    bulk_insert(conn, "keyframe_poses", {
        "revision": [revision] * len(keyframes), "agent_id": [k.agent_id for k in keyframes],
        "seq": [k.seq for k in keyframes], **pose_columns("world", [k.T_world_keyframe for k in keyframes])})
    return revision


def keyframe_columns(kfs: Sequence[KeyframeRecord], received_at: float) -> dict[str, list]:
    """The ``keyframes`` table's columns for ``bulk_insert`` (also the ingest benchmark's floor: the same rows
    written with no checks)."""
    return {"agent_id": [k.agent_id for k in kfs], "seq": [k.seq for k in kfs], "stamp": [k.stamp for k in kfs],
            "received_at": [received_at] * len(kfs), **pose_columns("odom", [k.T_odom_keyframe for k in kfs]),
            "n_points": [k.n_points for k in kfs], "scan_xyzi": [k.scan_xyzi for k in kfs],
            "scan_labels": [k.scan_labels for k in kfs], "content_hash": [k.content_hash for k in kfs]}


class _IngestPlan:
    """Decides the outcome of every item of one ingest transaction, then bulk-writes the accepted."""

    def __init__(self, conn: sa.Connection, items: Sequence[KeyframeRecord | ObservationBatchRecord]):
        self.conn = conn
        self.items = items
        agents = sorted({item.agent_id for item in items})
        self.known_agents = {r[0] for r in conn.execute(
            sa.text("SELECT agent_id FROM agents WHERE agent_id IN :ids").bindparams(_expanding("ids")),
            {"ids": agents})} if agents else set()
        self.keyframe_hash = self._existing("keyframes", "seq",
                                            [(i.agent_id, i.seq) for i in items if isinstance(i, KeyframeRecord)])
        self.batch_hash = self._existing_batches([i for i in items if isinstance(i, ObservationBatchRecord)])
        self.new_keyframes: list[KeyframeRecord] = []
        self.new_batches: list[ObservationBatchRecord] = []

    def _existing(self, table: str, seq_col: str, keys: list[tuple[str, int]]) -> dict:
        if not keys:
            return {}
        rows = self.conn.execute(sa.text(
            f"SELECT agent_id, {seq_col} AS s, content_hash FROM {table} WHERE agent_id IN :agents AND {seq_col} IN :seqs"
        ).bindparams(_expanding("agents"), _expanding("seqs")),
            {"agents": sorted({a for a, _ in keys}), "seqs": sorted({s for _, s in keys})}).all()
        return {(r.agent_id, r.s): r.content_hash for r in rows}

    def _existing_batches(self, batches: list[ObservationBatchRecord]) -> dict:
        if not batches:
            return {}
        kf_keys = sorted({(b.agent_id, b.keyframe_seq) for b in batches})
        self.keyframe_hash.update(self._existing("keyframes", "seq", kf_keys))
        rows = self.conn.execute(sa.text(
            "SELECT agent_id, keyframe_seq, batch, content_hash FROM observation_batches "
            "WHERE agent_id IN :agents AND keyframe_seq IN :seqs").bindparams(_expanding("agents"), _expanding("seqs")),
            {"agents": sorted({a for a, _ in kf_keys}), "seqs": sorted({s for _, s in kf_keys})}).all()
        return {(r.agent_id, r.keyframe_seq, r.batch): r.content_hash for r in rows}

    def execute(self) -> list[WriteOutcome]:
        outcomes = [self._decide(item) for item in self.items]
        if self.new_keyframes or self.new_batches:
            self._take_commit_order()
        self._write_keyframes()
        self._write_batches()
        return outcomes

    def _take_commit_order(self) -> None:
        """The workers consume keyframes by ``arrival`` and observations by ``obs_id`` (sequence defaults) and go
        on after the last one they saw, so a number must never become visible after a larger one. Several ingest
        servers write at once on PostgreSQL: each takes this transaction lock before drawing numbers and holds it
        to commit, so numbers are drawn in commit order (DuckDB has one writing process, serialised already)."""
        if self.conn.dialect.name == "postgresql":
            self.conn.execute(sa.text("SELECT pg_advisory_xact_lock(:key)"), {"key": advisory_key("ingest-order")})

    def _decide(self, item) -> WriteOutcome:
        if item.agent_id not in self.known_agents:
            return WriteOutcome(WriteStatus.UNKNOWN_AGENT, f"agent {item.agent_id!r} is not registered: call RegisterAgent")
        if isinstance(item, KeyframeRecord):
            return self._decide_key(self.keyframe_hash, (item.agent_id, item.seq), item, self.new_keyframes,
                                    f"keyframe {item.seq} of agent {item.agent_id!r}")
        if (item.agent_id, item.keyframe_seq) not in self.keyframe_hash:
            return WriteOutcome(WriteStatus.MISSING_KEYFRAME,
                                f"keyframe {item.keyframe_seq} of agent {item.agent_id!r} is not stored: send it first")
        return self._decide_key(self.batch_hash, (item.agent_id, item.keyframe_seq, item.batch), item,
                                self.new_batches, f"observation batch {item.batch} of keyframe {item.keyframe_seq}")

    @staticmethod
    def _decide_key(known: dict, key, item, accepted: list, what: str) -> WriteOutcome:
        stored = known.get(key)
        if stored is None:
            known[key] = item.content_hash
            accepted.append(item)
            return WriteOutcome(WriteStatus.STORED)
        if stored == item.content_hash:
            return WriteOutcome(WriteStatus.DUPLICATE, f"{what} was already stored")
        return WriteOutcome(WriteStatus.CONFLICT, f"{what} is already stored with different content")

    def _write_keyframes(self) -> None:
        bulk_insert(self.conn, "keyframes", keyframe_columns(self.new_keyframes, time.time()))

    def _write_batches(self) -> None:
        batches = self.new_batches
        now = time.time()
        bulk_insert(self.conn, "observation_batches", {
            "agent_id": [b.agent_id for b in batches], "keyframe_seq": [b.keyframe_seq for b in batches],
            "batch": [b.batch for b in batches], "received_at": [now] * len(batches),
            "n_static": [len(b.static) for b in batches], "n_dynamic": [len(b.dynamic) for b in batches],
            "content_hash": [b.content_hash for b in batches]})
        rows = [(b, kind, idx, o) for b in batches
                for kind, group in (("static", b.static), ("dynamic", b.dynamic)) for idx, o in enumerate(group)]
        if not rows:
            return
        bulk_insert(self.conn, "observations", {
            "agent_id": [b.agent_id for b, *_ in rows], "keyframe_seq": [b.keyframe_seq for b, *_ in rows],
            "batch": [b.batch for b, *_ in rows], "idx": [i for _, _, i, _ in rows], "kind": [k for _, k, _, _ in rows],
            "label": [o.label for *_, o in rows], "score": [float(o.score) for *_, o in rows],
            "camera_id": [o.camera_id for *_, o in rows],
            "track_instance_id": [getattr(o, "track_instance_id", None) for *_, o in rows],
            "obs_stamp": [getattr(o, "stamp", None) for *_, o in rows],
            "x": [o.position[0] for *_, o in rows], "y": [o.position[1] for *_, o in rows],
            "z": [o.position[2] for *_, o in rows], **box_columns([o.box for *_, o in rows]),
            "n_points": [getattr(o, "n_points", 0) for *_, o in rows],
            "points_xyzi": [getattr(o, "points_xyzi", None) for *_, o in rows]})


def open_store(url: str, *, check_schema: bool = True, read_only: bool = False) -> Store:
    """Open the store at ``url``; refuses a database not at the migration head (see `urbansg db upgrade`)."""
    engine = create_store_engine(url, read_only=read_only)
    try:
        if check_schema:
            require_head(engine, url)
    except Exception:
        engine.dispose()
        raise
    return Store(url, engine)
