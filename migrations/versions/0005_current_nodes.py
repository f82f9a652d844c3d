"""Schema v5: ``graph_current_nodes``, the current state of the scene graph in a space-clustered table.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15

One row per live node: its current version (the ``graph_node_versions`` row with ``valid_to IS NULL``) plus the
node's layer and kind, so a query over current objects reads one narrow table and joins nothing. The store's
revision writer keeps it EXACT in the same transaction as the versions (a changed node's row is deleted and
its new one inserted; a deleted node's row is removed), so it always equals
``SELECT ... FROM graph_node_versions v JOIN graph_nodes n USING (node_id) WHERE v.valid_to IS NULL``.
As-of queries keep reading ``graph_node_versions``.

- DuckDB: no index; the table is kept in Hilbert order of (x, y) so the min/max statistics (zone maps) of x and
  y let a small window skip almost every storage segment. Writes append to the end (unclustered);
  ``Store.compact_current_nodes`` (called by the ingest writer when idle, and by ``urbansg db compact``) rewrites
  the table in Hilbert order again. Correctness never depends on the order, only speed.
  ``graph_current_layout.clustered_revision`` records up to which graph revision the table was last clustered
  (rows with a later ``valid_from`` are the unclustered tail).
- PostgreSQL: primary key on node_id and a GiST index on ST_Point(x, y); readable by ``urbansg_sql_reader``.

This upgrade builds the table from the existing versions (in Hilbert order on DuckDB), so an upgraded database
answers every query exactly as before.
"""
from alembic import op
import sqlalchemy as sa

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

SQL_READER_ROLE = "urbansg_sql_reader"
COLUMNS = ("node_id, version, valid_from, layer, kind, label, x, y, z, box_cx, box_cy, box_cz, box_sx, box_sy, "
           "box_sz, box_qw, box_qx, box_qy, box_qz, attributes")


def upgrade() -> None:
    bind = op.get_bind()
    dialect = bind.dialect.name
    primary_key = [sa.PrimaryKeyConstraint("node_id")] if dialect == "postgresql" else []
    # DuckDB: no key index (an ART index would be maintained on every delete/insert of the writer and rebuilt by
    # each compaction, and nothing reads by it); the writer is the only path that writes the table.
    op.create_table(
        "graph_current_nodes",
        sa.Column("node_id", sa.BigInteger, nullable=False),
        sa.Column("version", sa.Integer, nullable=False),
        sa.Column("valid_from", sa.BigInteger, nullable=False),
        sa.Column("layer", sa.String(32), nullable=False),
        sa.Column("kind", sa.String(64), nullable=False),
        sa.Column("label", sa.Text, nullable=False, server_default=""),
        sa.Column("x", sa.Float(53), nullable=False),
        sa.Column("y", sa.Float(53), nullable=False),
        sa.Column("z", sa.Float(53), nullable=False),
        *[sa.Column(n, sa.Float(53)) for n in ("box_cx", "box_cy", "box_cz", "box_sx", "box_sy", "box_sz",
                                                "box_qw", "box_qx", "box_qy", "box_qz")],
        sa.Column("attributes", sa.JSON),
        *primary_key,
    )
    op.create_table(
        "graph_current_layout",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=False),
        sa.Column("clustered_revision", sa.BigInteger, nullable=False),
        sa.CheckConstraint("id = 1", name="ck_current_layout_one_row"),
    )
    source = ("SELECT v.node_id, v.version, v.valid_from, n.layer, n.kind, v.label, v.x, v.y, v.z, v.box_cx, "
              "v.box_cy, v.box_cz, v.box_sx, v.box_sy, v.box_sz, v.box_qw, v.box_qx, v.box_qy, v.box_qz, v.attributes "
              "FROM graph_node_versions v JOIN graph_nodes n ON n.node_id = v.node_id WHERE v.valid_to IS NULL")
    if dialect == "postgresql":
        op.execute(f"INSERT INTO graph_current_nodes ({COLUMNS}) {source} ORDER BY v.node_id")
        op.execute("CREATE INDEX ix_current_nodes_xy ON graph_current_nodes USING gist (ST_Point(x, y))")
        op.execute(f"GRANT SELECT ON graph_current_nodes, graph_current_layout TO {SQL_READER_ROLE}")
    else:
        extent = bind.exec_driver_sql(
            "SELECT min(x), min(y), max(x), max(y) FROM graph_node_versions WHERE valid_to IS NULL").one()
        order = "v.node_id"
        if extent[0] is not None:  # Hilbert order over the data's extent (padded: a single point is fine too)
            x0, y0, x1, y1 = (float(extent[0]) - 1, float(extent[1]) - 1, float(extent[2]) + 1, float(extent[3]) + 1)
            order = (f"ST_Hilbert(v.x, v.y, {{'min_x': {x0!r}, 'min_y': {y0!r}, 'max_x': {x1!r}, "
                     f"'max_y': {y1!r}}}::BOX_2D), v.node_id")
        op.execute(f"INSERT INTO graph_current_nodes ({COLUMNS}) {source} ORDER BY {order}")
    op.execute("INSERT INTO graph_current_layout (id, clustered_revision) "
               "SELECT 1, coalesce(max(revision), 0) FROM graph_revisions")


def downgrade() -> None:
    op.execute("DROP TABLE IF EXISTS graph_current_layout")
    op.execute("DROP TABLE IF EXISTS graph_current_nodes")
