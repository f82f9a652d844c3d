"""Schema v8: ``objects`` / ``objects_history`` show whether an object is believed (``confirmed``) and its
``existence`` score.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16

Since issue 14 the fusion keeps every candidate but believes an object only with evidence (scenegraph/fusion.py,
docs/SCENEGRAPH.md): ``attributes.confirmed`` (seen from enough keyframes, existence high enough, a class that
can be believed) and ``attributes.existence`` (1 - prod over its keyframes of (1 - the best detection score in
that keyframe)). The views carry both as columns so `SELECT * FROM objects WHERE confirmed` is the believed map;
nodes written before v8 have neither attribute (NULL). No other view depends on these two.
"""
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None

SQL_READER_ROLE = "urbansg_sql_reader"
COLUMNS = ("node_id AS object_id, kind, label, x, y, z, box_cx, box_cy, box_cz, box_sx, box_sy, box_sz, "
           "box_qw, box_qx, box_qy, box_qz, attributes, geom, version, valid_from, valid_to")
EVIDENCE = (", CAST(attributes->>'confirmed' AS BOOLEAN) AS confirmed, "
            "CAST(attributes->>'existence' AS DOUBLE PRECISION) AS existence")


def _create(extra: str) -> None:
    select = f"SELECT {COLUMNS}{extra} FROM graph_node_history WHERE layer = 'static'"
    op.execute("DROP VIEW IF EXISTS objects")
    op.execute("DROP VIEW IF EXISTS objects_history")
    op.execute(f"CREATE VIEW objects_history AS {select}")
    op.execute(f"CREATE VIEW objects AS {select} AND valid_to IS NULL")
    if op.get_bind().dialect.name == "postgresql":
        op.execute(f"GRANT SELECT ON objects, objects_history TO {SQL_READER_ROLE}")


def upgrade() -> None:
    _create(EVIDENCE)


def downgrade() -> None:
    _create("")
