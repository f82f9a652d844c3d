"""Schema v10: the store's geodetic origin, and ``lon``, ``lat``, ``alt``, ``geom_wgs84`` in every view with x, y, z.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-22

``geodetic_origin`` holds at most one row: where the world frame (the SLAM map frame) is on the Earth
(urbansg/core/geodetic.py): ``lat``, ``lon`` of its (0, 0), ``yaw_deg`` of its x axis counter-clockwise from east,
``altitude_m`` of z = 0 when known, and ``proj``, the PROJ definition of its east/north plane (an azimuthal
equidistant projection on WGS84 about the origin). It is written once (`urbansg db upgrade --origin`, `serve
--origin`); graph_store/geodetic.py refuses a different second one.

The views compute lon/lat when read: the world geometry rotated by the yaw, then ST_Transform to WGS84 from
``proj`` (DuckDB spatial takes the PROJ text) or from SRID 910001 (PostGIS: the spatial_ref_sys entry with the same
PROJ text, written with the origin; PostGIS caches a transformation per SRID, not per text). The origin is one fact about the whole frame, so every version of every node, current or as of any
revision, takes its lon/lat from the same origin, including rows written before the origin was recorded. Without an
origin the new columns are NULL. ``alt`` = z + ``altitude_m`` (the frame's curvature is ignored: 8 cm at 1 km).
``geom_wgs84`` is lon/lat (x = lon), SRID 4326 on PostGIS. The old columns keep their names and meaning; the new
ones sit next to x, y, z and geom, so a ``SELECT *`` sees more columns. Views are recreated (PostgreSQL cannot add a
column in the middle of one) and SELECT is granted to ``urbansg_sql_reader`` on PostgreSQL.
"""
import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None

SQL_READER_ROLE = "urbansg_sql_reader"
WORLD_SRID = 910001  # PostgreSQL: the world frame's spatial_ref_sys entry (written with the origin, graph_store/geodetic.py)
BOX = "box_cx, box_cy, box_cz, box_sx, box_sy, box_sz, box_qw, box_qx, box_qy, box_qz"
# DuckDB reads the one origin row through a join; PostgreSQL through scalar subqueries, evaluated once per query
# (InitPlans) and only when a query selects a geodetic column
ORIGIN_JOIN = {"duckdb": " LEFT JOIN geodetic_origin o ON TRUE", "postgresql": ""}


def _origin(dialect: str, column: str) -> str:
    """A column of the origin row: NULL while the store has none."""
    return f"o.{column}" if dialect == "duckdb" else f"(SELECT {column} FROM geodetic_origin)"


def _wgs84(dialect: str, geom: str) -> str:
    """``geom`` (world frame) in WGS84 lon/lat, NULL without an origin. DuckDB transforms from the stored PROJ
    text (its transformation is made once per query); PostGIS from the origin's spatial_ref_sys entry, since it
    would build a PROJ transformation per row from text (milliseconds each) but caches one per SRID."""
    rotated = f"ST_Rotate({geom}, radians({_origin(dialect, 'yaw_deg')}))"
    if dialect == "postgresql":
        return f"ST_Transform(ST_SetSRID({rotated}, {_origin(dialect, str(WORLD_SRID))}), 4326)"
    return f"ST_Transform({rotated}, {_origin(dialect, 'proj')}, 'OGC:CRS84')"  # OGC:CRS84: lon first, as in GIS


def _geodetic_columns(dialect: str, x: str, y: str, z: str) -> tuple[str, str]:
    """(lon, lat, alt columns; the geom_wgs84 column) of a point."""
    point = _wgs84(dialect, f"ST_Point({x}, {y})")
    return (f"ST_X({point}) AS lon, ST_Y({point}) AS lat, {z} + {_origin(dialect, 'altitude_m')} AS alt",
            f"{point} AS geom_wgs84")


def _node_history(dialect: str, geodetic: bool) -> str:
    box = ", ".join(f"v.{c.strip()}" for c in BOX.split(","))
    lonlat, geom_wgs84 = _geodetic_columns(dialect, "v.x", "v.y", "v.z")
    return f"""
        SELECT n.node_id, n.layer, n.kind, v.version, v.valid_from, v.valid_to, v.label, v.x, v.y, v.z,
               {lonlat + ', ' if geodetic else ''}{box}, v.attributes, ST_Point(v.x, v.y) AS geom{', ' + geom_wgs84 if geodetic else ''}
        FROM graph_nodes n JOIN graph_node_versions v ON v.node_id = n.node_id{ORIGIN_JOIN[dialect] if geodetic else ''}"""


LAYER_EXTRA = {
    "objects": ("layer = 'static'", ", CAST(attributes->>'confirmed' AS BOOLEAN) AS confirmed, "
                                    "CAST(attributes->>'existence' AS DOUBLE PRECISION) AS existence"),
    "intersections": ("layer = 'road' AND kind = 'intersection'", ""),
    "dynamic_tracks": ("layer = 'dynamic'",
                       ", CAST(attributes->>'parked' AS BOOLEAN) AS parked, attributes->>'agent_id' AS agent_id"),
}
LAYER_ID = {"objects": "object_id", "intersections": "intersection_id", "dynamic_tracks": "track_id"}


def _layer_select(name: str, geodetic: bool) -> str:
    where, extra = LAYER_EXTRA[name]
    geo = ("lon, lat, alt, ", ", geom_wgs84") if geodetic else ("", "")
    columns = (f"node_id AS {LAYER_ID[name]}, kind, label, x, y, z, {geo[0]}{BOX}, attributes, geom{geo[1]}, "
               f"version, valid_from, valid_to")
    return f"SELECT {columns}{extra} FROM graph_node_history WHERE {where}"


def _roads_select(dialect: str, current: bool, geodetic: bool) -> str:
    """Migration 0007's roads (current: the live version, edges and intersections; else every version with the
    edges live when it began), plus the geodetic columns."""
    geojson = ("ST_Force2D(ST_GeomFromGeoJSON('{\"type\": \"LineString\", \"coordinates\": ' || "
               "CAST((r.attributes->'polyline') AS VARCHAR) || '}'))")
    if dialect == "postgresql":
        geojson = f"ST_SetSRID({geojson.replace('AS VARCHAR', 'AS TEXT')}, 0)"
    if current:
        edge, node, where = "{e}.valid_to IS NULL", "{n}.valid_to IS NULL", " AND r.valid_to IS NULL"
    else:
        edge = "{e}.valid_from <= r.valid_from AND ({e}.valid_to IS NULL OR {e}.valid_to > r.valid_from)"
        node = "{n}.valid_from <= r.valid_from AND ({n}.valid_to IS NULL OR {n}.valid_to > r.valid_from)"
        where = ""
    select = f"""
        SELECT r.node_id AS road_id, r.label, r.version, r.valid_from, r.valid_to,
               a.node_id AS from_intersection, b.node_id AS to_intersection,
               CAST((r.attributes->>'length_m') AS DOUBLE PRECISION) AS length_m, (r.attributes->>'kind') AS road_kind,
               r.x, r.y, r.z,{' r.lon, r.lat, r.alt,' if geodetic else ''}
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
    if not geodetic:
        return select
    return f"""
        SELECT q.road_id, q.label, q.version, q.valid_from, q.valid_to, q.from_intersection, q.to_intersection,
               q.length_m, q.road_kind, q.x, q.y, q.z, q.lon, q.lat, q.alt, q.geom,
               {_wgs84(dialect, 'q.geom')} AS geom_wgs84, q.attributes
        FROM ({select}) q{ORIGIN_JOIN[dialect]}"""


def _poses_history(dialect: str, geodetic: bool) -> str:
    lonlat, geom_wgs84 = _geodetic_columns(dialect, "p.world_tx", "p.world_ty", "p.world_tz")
    return f"""
        SELECT p.agent_id, p.seq, k.stamp, p.world_tx AS x, p.world_ty AS y, p.world_tz AS z,{' ' + lonlat + ',' if geodetic else ''}
               p.world_qx AS qx, p.world_qy AS qy, p.world_qz AS qz, p.world_qw AS qw, p.revision,
               ST_Point(p.world_tx, p.world_ty) AS geom{', ' + geom_wgs84 if geodetic else ''}
        FROM keyframe_poses p JOIN keyframes k ON k.agent_id = p.agent_id AND k.seq = p.seq{ORIGIN_JOIN[dialect] if geodetic else ''}"""


POSES = """SELECT h.* FROM poses_history h
    WHERE h.revision = (SELECT max(q.revision) FROM keyframe_poses q WHERE q.agent_id = h.agent_id AND q.seq = h.seq)"""
# dependants first
VIEWS = ("roads", "roads_history", "objects", "objects_history", "intersections", "intersections_history",
         "dynamic_tracks", "dynamic_tracks_history", "graph_nodes_current", "graph_node_history", "poses",
         "poses_history")


def _recreate_views(geodetic: bool) -> None:
    dialect = op.get_bind().dialect.name
    for view in VIEWS:
        op.execute(f"DROP VIEW IF EXISTS {view}")
    op.execute(f"CREATE VIEW graph_node_history AS {_node_history(dialect, geodetic)}")
    op.execute("CREATE VIEW graph_nodes_current AS SELECT * FROM graph_node_history WHERE valid_to IS NULL")
    for name in LAYER_ID:
        select = _layer_select(name, geodetic)
        op.execute(f"CREATE VIEW {name}_history AS {select}")
        op.execute(f"CREATE VIEW {name} AS {select} AND valid_to IS NULL")
    op.execute(f"CREATE VIEW roads_history AS {_roads_select(dialect, current=False, geodetic=geodetic)}")
    op.execute(f"CREATE VIEW roads AS {_roads_select(dialect, current=True, geodetic=geodetic)}")
    op.execute(f"CREATE VIEW poses_history AS {_poses_history(dialect, geodetic)}")
    op.execute(f"CREATE VIEW poses AS {POSES}")
    if dialect == "postgresql":
        grants = ", ".join(VIEWS + (("geodetic_origin",) if geodetic else ()))
        op.execute(f"GRANT SELECT ON {grants} TO {SQL_READER_ROLE}")


def upgrade() -> None:
    op.create_table(
        "geodetic_origin",
        sa.Column("singleton", sa.Integer, primary_key=True, autoincrement=False),
        sa.Column("lat", sa.Float(53), nullable=False),
        sa.Column("lon", sa.Float(53), nullable=False),
        sa.Column("yaw_deg", sa.Float(53), nullable=False),
        sa.Column("altitude_m", sa.Float(53)),
        sa.Column("proj", sa.Text, nullable=False),
        sa.Column("source", sa.Text, nullable=False),  # who recorded it: 'db upgrade', 'serve', ...
        sa.Column("recorded_at", sa.Float(53), nullable=False),  # Unix seconds
        sa.CheckConstraint("singleton = 1", name="ck_geodetic_origin_singleton"),
    )
    _recreate_views(geodetic=True)


def downgrade() -> None:
    _recreate_views(geodetic=False)
    op.drop_table("geodetic_origin")
    if op.get_bind().dialect.name == "postgresql":
        op.execute(f"DELETE FROM spatial_ref_sys WHERE srid = {WORLD_SRID}")
