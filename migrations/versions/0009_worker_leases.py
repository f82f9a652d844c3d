"""Schema v9: ``worker_leases``, the fencing token of the elected workers (issue 16).

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-21

One row per role ('slam', 'scenegraph'): ``epoch`` grows by one each time a worker takes the role's lock
(graph_store/worker_lock.py). A worker writes its revisions only while the row still holds the epoch it took
(checked inside the revision's transaction), so a worker that lost its lock without knowing it (its lock
connection dropped, a standby took over) cannot publish after the new leader.
"""
import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "worker_leases",
        sa.Column("role", sa.Text, primary_key=True),
        sa.Column("epoch", sa.BigInteger, nullable=False),
        sa.Column("holder", sa.Text, nullable=False),
        sa.Column("acquired_at", sa.Float(53), nullable=False),  # Unix seconds, like received_at
    )


def downgrade() -> None:
    op.drop_table("worker_leases")
