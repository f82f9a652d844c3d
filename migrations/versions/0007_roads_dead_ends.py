"""Schema v7: the ``roads`` view shows every road, dead ends and roads without intersections too; ``roads_history``.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16

Since issue 14 a road is any driven street (scenegraph/roads.py): between two intersections ('road_from' and
'road_to' edges), from one intersection to a dead end or the end of a drive (only 'road_from'), or a drive that
passed no intersection (no edge). The 0003 view inner-joined both ends, so only the first kind showed. Now:
- ``from_intersection`` / ``to_intersection`` are the node ids of the road's 'road_from' / 'road_to'
  intersections, NULL where the road ends freely (LEFT JOINs);
- ``geom`` is the road's own polyline (``attributes.polyline``, 2D) where stored, else the straight line between
  its intersections, else its point; ``length_m`` the road's driven length (``attributes.length_m``);
- ``roads_history`` is one row per road version; its ends are the edges live when the version began (the
  builder writes a new version whenever it changes a road's edges).
Both backends build the polyline with ST_GeomFromGeoJSON; PostGIS gives that SRID 4326, so it is set back to 0
like every other ``geom`` (ST_Point). No other view depends on ``roads``. SELECT is granted to
``urbansg_sql_reader`` on PostgreSQL.
"""
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None

SQL_READER_ROLE = "urbansg_sql_reader"

# the 0003 definition, for the downgrade
ROADS_0003 = """
    SELECT r.node_id AS road_id, r.label, r.version, r.valid_from, r.valid_to,
           a.node_id AS from_intersection, b.node_id AS to_intersection,
           r.x, r.y, r.z, ST_MakeLine(ST_Point(a.x, a.y), ST_Point(b.x, b.y)) AS geom, r.attributes
    FROM graph_node_history r
    JOIN graph_edges ea ON ea.source = r.node_id AND ea.kind = 'road_from'
    JOIN graph_edges eb ON eb.source = r.node_id AND eb.kind = 'road_to'
    JOIN graph_node_history a ON a.node_id = ea.target
    JOIN graph_node_history b ON b.node_id = eb.target
    WHERE r.layer = 'road' AND r.kind = 'road'
      AND r.valid_to IS NULL AND ea.valid_to IS NULL AND eb.valid_to IS NULL AND a.valid_to IS NULL
      AND b.valid_to IS NULL"""


def _roads_select(dialect: str, current: bool) -> str:
    """``current``: the live version, edges and intersections; else every version with the edges live when it began."""
    geojson = ("ST_Force2D(ST_GeomFromGeoJSON('{\"type\": \"LineString\", \"coordinates\": ' || "
               "CAST((r.attributes->'polyline') AS VARCHAR) || '}'))")
    if dialect == "postgresql":
        geojson = f"ST_SetSRID({geojson.replace('AS VARCHAR', 'AS TEXT')}, 0)"
    if current:
        edge = "{e}.valid_to IS NULL"
        node = "{n}.valid_to IS NULL"
        where = " AND r.valid_to IS NULL"
    else:
        edge = "{e}.valid_from <= r.valid_from AND ({e}.valid_to IS NULL OR {e}.valid_to > r.valid_from)"
        node = "{n}.valid_from <= r.valid_from AND ({n}.valid_to IS NULL OR {n}.valid_to > r.valid_from)"
        where = ""
    return f"""
        SELECT r.node_id AS road_id, r.label, r.version, r.valid_from, r.valid_to,
               a.node_id AS from_intersection, b.node_id AS to_intersection,
               CAST((r.attributes->>'length_m') AS DOUBLE PRECISION) AS length_m, (r.attributes->>'kind') AS road_kind,
               r.x, r.y, r.z,
               CASE WHEN (r.attributes->'polyline') IS NOT NULL AND json_array_length(r.attributes->'polyline') >= 2
                    THEN {geojson}
                    WHEN a.node_id IS NOT NULL AND b.node_id IS NOT NULL
                    THEN ST_MakeLine(ST_Point(a.x, a.y), ST_Point(b.x, b.y))
                    ELSE ST_Point(r.x, r.y) END AS geom,
               r.attributes
        FROM graph_node_history r
        LEFT JOIN graph_edges ea ON ea.source = r.node_id AND ea.kind = 'road_from' AND {edge.format(e='ea')}
        LEFT JOIN graph_node_history a ON a.node_id = ea.target AND {node.format(n='a')}
        LEFT JOIN graph_edges eb ON eb.source = r.node_id AND eb.kind = 'road_to' AND {edge.format(e='eb')}
        LEFT JOIN graph_node_history b ON b.node_id = eb.target AND {node.format(n='b')}
        WHERE r.layer = 'road' AND r.kind = 'road'{where}"""


def upgrade() -> None:
    dialect = op.get_bind().dialect.name
    op.execute("DROP VIEW IF EXISTS roads")
    op.execute(f"CREATE VIEW roads_history AS {_roads_select(dialect, current=False)}")
    op.execute(f"CREATE VIEW roads AS {_roads_select(dialect, current=True)}")
    if dialect == "postgresql":
        op.execute(f"GRANT SELECT ON roads, roads_history TO {SQL_READER_ROLE}")


def downgrade() -> None:
    op.execute("DROP VIEW IF EXISTS roads")
    op.execute("DROP VIEW IF EXISTS roads_history")
    op.execute(f"CREATE VIEW roads AS {ROADS_0003}")
    if op.get_bind().dialect.name == "postgresql":
        op.execute(f"GRANT SELECT ON roads TO {SQL_READER_ROLE}")
