"""Schema v2: the SLAM worker's durable state (consumed keyframes with descriptors, accepted loop edges).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14

Rows are written in the same transaction as the pose revision they belong to, so the worker's
last consumed arrival number (max arrival of slam_keyframes) always matches the published graph.
"""
from alembic import op
import sqlalchemy as sa

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def _pose_columns(prefix: str) -> list[sa.Column]:
    names = ("tx", "ty", "tz", "qw", "qx", "qy", "qz")
    return [sa.Column(f"{prefix}_{n}", sa.Float(53), nullable=False) for n in names]


def upgrade() -> None:
    op.create_table(
        "slam_keyframes",
        sa.Column("arrival", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("node_key", sa.BigInteger, nullable=False),
        sa.Column("agent_id", sa.String(64), nullable=False),
        sa.Column("seq", sa.BigInteger, nullable=False),
        sa.Column("revision", sa.BigInteger, sa.ForeignKey("pose_revisions.revision"), nullable=False),
        sa.Column("descriptor", sa.LargeBinary, nullable=False),  # Scan Context, float32 rings x sectors
        sa.UniqueConstraint("node_key"),
        sa.UniqueConstraint("agent_id", "seq"),
        sa.ForeignKeyConstraint(["agent_id", "seq"], ["keyframes.agent_id", "keyframes.seq"]),
    )
    op.create_table(
        "slam_loop_edges",
        sa.Column("edge_id", sa.BigInteger, primary_key=True, autoincrement=False),  # acceptance order
        sa.Column("query_arrival", sa.BigInteger, nullable=False),
        sa.Column("target_agent", sa.String(64), nullable=False),
        sa.Column("target_seq", sa.BigInteger, nullable=False),
        sa.Column("source_agent", sa.String(64), nullable=False),
        sa.Column("source_seq", sa.BigInteger, nullable=False),
        *_pose_columns("target_source"),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("sc_distance", sa.Float(53)),
        sa.Column("fitness", sa.Float(53), nullable=False),
        sa.Column("inlier_ratio", sa.Float(53), nullable=False),
        sa.Column("joined", sa.Boolean, nullable=False),
        sa.Column("revision", sa.BigInteger, sa.ForeignKey("pose_revisions.revision"), nullable=False),
        sa.ForeignKeyConstraint(["target_agent", "target_seq"], ["keyframes.agent_id", "keyframes.seq"]),
        sa.ForeignKeyConstraint(["source_agent", "source_seq"], ["keyframes.agent_id", "keyframes.seq"]),
        sa.CheckConstraint("kind IN ('scancontext', 'proximity')", name="ck_loop_edges_kind"),
    )
    op.create_index("ix_loop_edges_query", "slam_loop_edges", ["query_arrival"])


def downgrade() -> None:
    op.drop_index("ix_loop_edges_query", "slam_loop_edges")
    op.drop_table("slam_loop_edges")
    op.drop_table("slam_keyframes")
