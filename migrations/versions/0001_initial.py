"""Schema v1: agents, keyframes, observations, pose-graph revisions, the versioned scene graph.

Revision ID: 0001
Revises:
Create Date: 2026-12-14

Frozen once released: later changes go into new revisions, never into this file.
"""
from alembic import op
import sqlalchemy as sa

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

SEQUENCES = ("keyframe_arrival_seq", "observation_id_seq", "pose_revision_seq", "graph_revision_seq",
             "graph_node_id_seq", "graph_edge_id_seq", "graph_event_id_seq")

EVENT_KINDS = ("create", "update", "merge", "split", "retransform", "delete")


def _pose_columns(prefix: str) -> list[sa.Column]:
    """A rigid transform as translation + unit quaternion (w, x, y, z)."""
    names = ("tx", "ty", "tz", "qw", "qx", "qy", "qz")
    return [sa.Column(f"{prefix}_{n}", sa.Float(53), nullable=False) for n in names]


def _box_columns() -> list[sa.Column]:
    names = ("box_cx", "box_cy", "box_cz", "box_sx", "box_sy", "box_sz", "box_qw", "box_qx", "box_qy", "box_qz")
    return [sa.Column(n, sa.Float(53)) for n in names]


def _nextval(sequence: str) -> sa.TextClause:
    return sa.text(f"nextval('{sequence}')")


def upgrade() -> None:
    dialect = op.get_bind().dialect.name
    for name in SEQUENCES:
        op.execute(f"CREATE SEQUENCE {name} START 1")
    if dialect == "postgresql":
        op.execute("CREATE EXTENSION IF NOT EXISTS postgis")
        op.execute("CREATE EXTENSION IF NOT EXISTS btree_gist")

    op.create_table(
        "agents",
        sa.Column("agent_id", sa.String(64), primary_key=True),
        sa.Column("description", sa.Text, nullable=False, server_default=""),
        sa.Column("registered_at", sa.Float(53), nullable=False),
    )
    op.create_table(
        "keyframes",
        sa.Column("agent_id", sa.String(64), sa.ForeignKey("agents.agent_id"), nullable=False),
        sa.Column("seq", sa.BigInteger, nullable=False),
        sa.Column("arrival", sa.BigInteger, nullable=False, server_default=_nextval("keyframe_arrival_seq")),
        sa.Column("stamp", sa.Float(53), nullable=False),
        sa.Column("received_at", sa.Float(53), nullable=False),
        *_pose_columns("odom"),
        sa.Column("n_points", sa.Integer, nullable=False),
        sa.Column("scan_xyzi", sa.LargeBinary, nullable=False),
        sa.Column("scan_labels", sa.LargeBinary),
        sa.Column("content_hash", sa.String(64), nullable=False),
        sa.PrimaryKeyConstraint("agent_id", "seq"),
        sa.UniqueConstraint("arrival"),
        sa.CheckConstraint("n_points > 0", name="ck_keyframes_points"),
    )
    op.create_table(
        "observation_batches",
        sa.Column("agent_id", sa.String(64), nullable=False),
        sa.Column("keyframe_seq", sa.BigInteger, nullable=False),
        sa.Column("batch", sa.Integer, nullable=False),
        sa.Column("received_at", sa.Float(53), nullable=False),
        sa.Column("n_static", sa.Integer, nullable=False),
        sa.Column("n_dynamic", sa.Integer, nullable=False),
        sa.Column("content_hash", sa.String(64), nullable=False),
        sa.PrimaryKeyConstraint("agent_id", "keyframe_seq", "batch"),
        sa.ForeignKeyConstraint(["agent_id", "keyframe_seq"], ["keyframes.agent_id", "keyframes.seq"]),
    )
    op.create_table(
        "observations",
        sa.Column("obs_id", sa.BigInteger, primary_key=True, autoincrement=False, server_default=_nextval("observation_id_seq")),
        sa.Column("agent_id", sa.String(64), nullable=False),
        sa.Column("keyframe_seq", sa.BigInteger, nullable=False),
        sa.Column("batch", sa.Integer, nullable=False),
        sa.Column("idx", sa.Integer, nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("label", sa.Text, nullable=False),
        sa.Column("score", sa.Float(53), nullable=False),
        sa.Column("camera_id", sa.Text, nullable=False, server_default=""),
        sa.Column("track_instance_id", sa.BigInteger),
        sa.Column("obs_stamp", sa.Float(53)),
        sa.Column("x", sa.Float(53), nullable=False),
        sa.Column("y", sa.Float(53), nullable=False),
        sa.Column("z", sa.Float(53), nullable=False),
        *_box_columns(),
        sa.Column("n_points", sa.Integer, nullable=False, server_default="0"),
        sa.Column("points_xyzi", sa.LargeBinary),
        sa.UniqueConstraint("agent_id", "keyframe_seq", "batch", "kind", "idx"),
        sa.ForeignKeyConstraint(["agent_id", "keyframe_seq", "batch"],
                                ["observation_batches.agent_id", "observation_batches.keyframe_seq",
                                 "observation_batches.batch"]),
        sa.CheckConstraint("kind IN ('static', 'dynamic')", name="ck_observations_kind"),
    )

    op.create_table(
        "pose_revisions",
        sa.Column("revision", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("created_at", sa.Float(53), nullable=False),
        sa.Column("cause", sa.Text, nullable=False),
        sa.Column("diagnostics", sa.JSON),
    )
    op.create_table(
        "pose_revision_agents",
        sa.Column("revision", sa.BigInteger, sa.ForeignKey("pose_revisions.revision"), nullable=False),
        sa.Column("agent_id", sa.String(64), sa.ForeignKey("agents.agent_id"), nullable=False),
        sa.Column("map_id", sa.Text, nullable=False),
        *_pose_columns("world_odom"),
        sa.PrimaryKeyConstraint("revision", "agent_id"),
    )
    # Keyframe poses changed in a revision (deltas): the pose as of R is the newest row with revision <= R.
    op.create_table(
        "keyframe_poses",
        sa.Column("revision", sa.BigInteger, sa.ForeignKey("pose_revisions.revision"), nullable=False),
        sa.Column("agent_id", sa.String(64), nullable=False),
        sa.Column("seq", sa.BigInteger, nullable=False),
        *_pose_columns("world"),
        sa.PrimaryKeyConstraint("agent_id", "seq", "revision"),
        sa.ForeignKeyConstraint(["agent_id", "seq"], ["keyframes.agent_id", "keyframes.seq"]),
    )

    op.create_table(
        "graph_revisions",
        sa.Column("revision", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("created_at", sa.Float(53), nullable=False),
        sa.Column("cause_kind", sa.String(32), nullable=False),
        sa.Column("cause_ref", sa.Text, nullable=False, server_default=""),
        sa.Column("pose_revision", sa.BigInteger),
    )
    op.create_table(
        "graph_nodes",
        sa.Column("node_id", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("layer", sa.String(32), nullable=False),
        sa.Column("kind", sa.String(64), nullable=False),
        sa.Column("created_revision", sa.BigInteger, sa.ForeignKey("graph_revisions.revision"), nullable=False),
    )
    # Each version is valid over [valid_from, valid_to) in graph revisions; valid_to NULL = current.
    op.create_table(
        "graph_node_versions",
        sa.Column("node_id", sa.BigInteger, sa.ForeignKey("graph_nodes.node_id"), nullable=False),
        sa.Column("version", sa.Integer, nullable=False),
        sa.Column("valid_from", sa.BigInteger, nullable=False),
        sa.Column("valid_to", sa.BigInteger),
        sa.Column("label", sa.Text, nullable=False, server_default=""),
        sa.Column("x", sa.Float(53), nullable=False),
        sa.Column("y", sa.Float(53), nullable=False),
        sa.Column("z", sa.Float(53), nullable=False),
        *_box_columns(),
        sa.Column("attributes", sa.JSON),
        sa.PrimaryKeyConstraint("node_id", "version"),
        sa.UniqueConstraint("node_id", "valid_from"),
        sa.CheckConstraint("valid_to IS NULL OR valid_to > valid_from", name="ck_node_versions_range"),
    )
    op.create_table(
        "graph_edges",
        sa.Column("edge_id", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("source", sa.BigInteger, sa.ForeignKey("graph_nodes.node_id"), nullable=False),
        sa.Column("target", sa.BigInteger, sa.ForeignKey("graph_nodes.node_id"), nullable=False),
        sa.Column("kind", sa.String(64), nullable=False),
        sa.Column("valid_from", sa.BigInteger, nullable=False),
        sa.Column("valid_to", sa.BigInteger),
        sa.Column("attributes", sa.JSON),
        sa.CheckConstraint("valid_to IS NULL OR valid_to > valid_from", name="ck_edges_range"),
    )
    _create_event_log(dialect)
    _create_indexes(dialect)


def _create_event_log(dialect: str) -> None:
    event_columns = [
        sa.Column("event_id", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("revision", sa.BigInteger, sa.ForeignKey("graph_revisions.revision"), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("cause_kind", sa.String(32), nullable=False),
        sa.Column("cause_ref", sa.Text, nullable=False),
        sa.Column("created_at", sa.Float(53), nullable=False),
        sa.Column("details", sa.Text, nullable=False),  # JSON text, hashed verbatim on DuckDB
        sa.CheckConstraint("kind IN (" + ", ".join(f"'{k}'" for k in EVENT_KINDS) + ")", name="ck_events_kind"),
    ]
    node_columns = [
        sa.Column("event_id", sa.BigInteger, sa.ForeignKey("graph_events.event_id"), nullable=False),
        sa.Column("node_id", sa.BigInteger, sa.ForeignKey("graph_nodes.node_id"), nullable=False),
        sa.Column("role", sa.String(16), nullable=False),
        sa.PrimaryKeyConstraint("event_id", "node_id", "role"),
    ]
    if dialect == "postgresql":
        op.create_table("graph_events", *event_columns)
        op.create_table("graph_event_nodes", *node_columns)
        _postgres_append_only("graph_events")
        _postgres_append_only("graph_event_nodes")
    else:
        _duckdb_append_only_tables(event_columns, node_columns)


def _postgres_append_only(table: str) -> None:
    op.execute(f"""
        CREATE OR REPLACE FUNCTION urbansg_reject_change() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN
            RAISE EXCEPTION 'the scene-graph event log is append-only: % on % refused', TG_OP, TG_TABLE_NAME
                USING ERRCODE = 'integrity_constraint_violation';
        END $$""")
    op.execute(f"CREATE TRIGGER {table}_append_only BEFORE UPDATE OR DELETE ON {table} "
               "FOR EACH ROW EXECUTE FUNCTION urbansg_reject_change()")
    op.execute(f"CREATE TRIGGER {table}_no_truncate BEFORE TRUNCATE ON {table} "
               "FOR EACH STATEMENT EXECUTE FUNCTION urbansg_reject_change()")


# DuckDB has no triggers. Each event row carries row_hash = sha256 of its columns (a CHECK makes
# the hash honest) and a guard table references (event_id, row_hash) by foreign key: DuckDB then
# refuses every UPDATE and DELETE of a guarded row. graph_event_nodes rows are all key, so a
# guard referencing the whole key does the same.
EVENT_ROW_HASH_SQL = (
    "sha256(concat_ws(chr(31), event_id::VARCHAR, revision::VARCHAR, kind, cause_kind, cause_ref, "
    "created_at::VARCHAR, details))"
)


def _duckdb_append_only_tables(event_columns: list[sa.Column], node_columns: list[sa.Column]) -> None:
    op.create_table(
        "graph_events",
        *event_columns,
        sa.Column("row_hash", sa.String(64), nullable=False),
        sa.UniqueConstraint("event_id", "row_hash"),
        sa.CheckConstraint(f"row_hash = {EVENT_ROW_HASH_SQL}", name="ck_events_row_hash"),
    )
    op.create_table(
        "graph_event_guard",
        sa.Column("event_id", sa.BigInteger, nullable=False),
        sa.Column("row_hash", sa.String(64), nullable=False),
        sa.ForeignKeyConstraint(["event_id", "row_hash"], ["graph_events.event_id", "graph_events.row_hash"]),
    )
    op.create_table("graph_event_nodes", *node_columns)
    op.create_table(
        "graph_event_nodes_guard",
        sa.Column("event_id", sa.BigInteger, nullable=False),
        sa.Column("node_id", sa.BigInteger, nullable=False),
        sa.Column("role", sa.String(16), nullable=False),
        sa.ForeignKeyConstraint(["event_id", "node_id", "role"],
                                ["graph_event_nodes.event_id", "graph_event_nodes.node_id", "graph_event_nodes.role"]),
    )


def _create_indexes(dialect: str) -> None:
    op.create_index("ix_observations_keyframe", "observations", ["agent_id", "keyframe_seq"])
    op.create_index("ix_event_nodes_node", "graph_event_nodes", ["node_id"])
    op.create_index("ix_events_revision", "graph_events", ["revision"])
    op.create_index("ix_edges_source", "graph_edges", ["source"])
    if dialect == "postgresql":
        # Only PostgreSQL can enforce non-overlapping version ranges in the database itself.
        op.execute("ALTER TABLE graph_node_versions ADD CONSTRAINT ex_node_versions_overlap EXCLUDE USING gist "
                   "(node_id WITH =, int8range(valid_from, valid_to) WITH &&)")
        op.execute("CREATE UNIQUE INDEX ux_node_versions_current ON graph_node_versions (node_id) "
                   "WHERE valid_to IS NULL")
        op.execute("CREATE INDEX ix_node_versions_current_xy ON graph_node_versions USING gist "
                   "(ST_Point(x, y)) WHERE valid_to IS NULL")
        op.execute("CREATE INDEX ix_keyframe_poses_revision ON keyframe_poses (revision)")


def downgrade() -> None:
    dialect = op.get_bind().dialect.name
    tables = ["graph_event_nodes_guard", "graph_event_nodes", "graph_event_guard", "graph_events", "graph_edges",
              "graph_node_versions", "graph_nodes", "graph_revisions", "keyframe_poses", "pose_revision_agents",
              "pose_revisions", "observations", "observation_batches", "keyframes", "agents"]
    for table in tables:
        op.execute(f"DROP TABLE IF EXISTS {table}" + (" CASCADE" if dialect == "postgresql" else ""))
    if dialect == "postgresql":
        op.execute("DROP FUNCTION IF EXISTS urbansg_reject_change()")
    for name in SEQUENCES:
        op.execute(f"DROP SEQUENCE IF EXISTS {name}")
