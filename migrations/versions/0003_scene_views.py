"""Schema v3: which observations make up which scene-graph node (versioned), and the SQL views for users.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14

Views are current by default; each ``*_history`` view carries ``valid_from`` / ``valid_to`` (graph revisions)
for as-of questions: ``WHERE valid_from <= R AND (valid_to IS NULL OR valid_to > R)``.
Every view has x, y, z columns and a ``geom`` usable with the spatial functions of DuckDB and PostGIS.
"""
from alembic import op
import sqlalchemy as sa

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

BOX = "v.box_cx, v.box_cy, v.box_cz, v.box_sx, v.box_sy, v.box_sz, v.box_qw, v.box_qx, v.box_qy, v.box_qz"
NODE_HISTORY = f"""
    SELECT n.node_id, n.layer, n.kind, v.version, v.valid_from, v.valid_to, v.label, v.x, v.y, v.z, {BOX},
           v.attributes, ST_Point(v.x, v.y) AS geom
    FROM graph_nodes n JOIN graph_node_versions v ON v.node_id = n.node_id"""


def _layer_views(name: str, where: str, extra: str = "") -> None:
    columns = "node_id AS {id}, kind, label, x, y, z, box_cx, box_cy, box_cz, box_sx, box_sy, box_sz, " \
              "box_qw, box_qx, box_qy, box_qz, attributes, geom, version, valid_from, valid_to"
    id_name = {"objects": "object_id", "intersections": "intersection_id", "dynamic_tracks": "track_id"}[name]
    select = f"SELECT {columns.format(id=id_name)}{extra} FROM graph_node_history WHERE {where}"
    op.execute(f"CREATE VIEW {name}_history AS {select}")
    op.execute(f"CREATE VIEW {name} AS {select} AND valid_to IS NULL")


def upgrade() -> None:
    op.create_table(
        "graph_node_observations",
        sa.Column("node_id", sa.BigInteger, sa.ForeignKey("graph_nodes.node_id"), nullable=False),
        sa.Column("obs_id", sa.BigInteger, sa.ForeignKey("observations.obs_id"), nullable=False),
        sa.Column("valid_from", sa.BigInteger, nullable=False),
        sa.Column("valid_to", sa.BigInteger),
        sa.PrimaryKeyConstraint("node_id", "obs_id", "valid_from"),
        sa.CheckConstraint("valid_to IS NULL OR valid_to > valid_from", name="ck_node_observations_range"),
    )
    op.create_index("ix_node_observations_obs", "graph_node_observations", ["obs_id"])
    op.create_table(
        "scene_builder_progress",
        sa.Column("singleton", sa.Integer, primary_key=True, autoincrement=False),
        sa.Column("pose_revision", sa.BigInteger, nullable=False),
        sa.Column("last_obs_id", sa.BigInteger, nullable=False),
        sa.Column("graph_revision", sa.BigInteger, nullable=False),
        sa.CheckConstraint("singleton = 1", name="ck_scene_builder_singleton"),
    )
    op.execute(f"CREATE VIEW graph_node_history AS {NODE_HISTORY}")
    op.execute("CREATE VIEW graph_nodes_current AS SELECT * FROM graph_node_history WHERE valid_to IS NULL")
    _layer_views("objects", "layer = 'static'")
    _layer_views("intersections", "layer = 'road' AND kind = 'intersection'")
    _layer_views("dynamic_tracks", "layer = 'dynamic'",
                 ", CAST(attributes->>'parked' AS BOOLEAN) AS parked, attributes->>'agent_id' AS agent_id")
    road = """
        SELECT r.node_id AS road_id, r.label, r.version, r.valid_from, r.valid_to,
               a.node_id AS from_intersection, b.node_id AS to_intersection,
               r.x, r.y, r.z, ST_MakeLine(ST_Point(a.x, a.y), ST_Point(b.x, b.y)) AS geom, r.attributes
        FROM graph_node_history r
        JOIN graph_edges ea ON ea.source = r.node_id AND ea.kind = 'road_from'
        JOIN graph_edges eb ON eb.source = r.node_id AND eb.kind = 'road_to'
        JOIN graph_node_history a ON a.node_id = ea.target
        JOIN graph_node_history b ON b.node_id = eb.target
        WHERE r.layer = 'road' AND r.kind = 'road'"""
    current = " AND r.valid_to IS NULL AND ea.valid_to IS NULL AND eb.valid_to IS NULL" \
              " AND a.valid_to IS NULL AND b.valid_to IS NULL"
    op.execute(f"CREATE VIEW roads AS {road}{current}")
    op.execute("""
        CREATE VIEW object_observations_history AS
        SELECT m.node_id AS object_id, m.valid_from, m.valid_to, o.obs_id, o.agent_id, o.keyframe_seq, o.kind,
               o.label, o.score, o.camera_id, o.track_instance_id, o.obs_stamp,
               o.x AS keyframe_x, o.y AS keyframe_y, o.z AS keyframe_z
        FROM graph_node_observations m JOIN observations o ON o.obs_id = m.obs_id""")
    op.execute("CREATE VIEW object_observations AS SELECT * FROM object_observations_history WHERE valid_to IS NULL")
    op.execute("""
        CREATE VIEW poses_history AS
        SELECT p.agent_id, p.seq, k.stamp, p.world_tx AS x, p.world_ty AS y, p.world_tz AS z,
               p.world_qx AS qx, p.world_qy AS qy, p.world_qz AS qz, p.world_qw AS qw, p.revision,
               ST_Point(p.world_tx, p.world_ty) AS geom
        FROM keyframe_poses p JOIN keyframes k ON k.agent_id = p.agent_id AND k.seq = p.seq""")
    op.execute("""
        CREATE VIEW poses AS SELECT h.* FROM poses_history h
        WHERE h.revision = (SELECT max(q.revision) FROM keyframe_poses q WHERE q.agent_id = h.agent_id AND q.seq = h.seq)""")
    op.execute("""
        CREATE VIEW events AS
        SELECT e.event_id, e.revision, e.kind, e.cause_kind, e.cause_ref, e.created_at, e.details,
               (SELECT string_agg(CAST(l.node_id AS VARCHAR) || ':' || l.role, ',' ORDER BY l.node_id, l.role)
                FROM graph_event_nodes l WHERE l.event_id = e.event_id) AS nodes
        FROM graph_events e""")


VIEWS = ("events", "poses", "poses_history", "object_observations", "object_observations_history", "roads",
         "dynamic_tracks", "dynamic_tracks_history", "intersections", "intersections_history", "objects",
         "objects_history", "graph_nodes_current", "graph_node_history")


def downgrade() -> None:
    for view in VIEWS:
        op.execute(f"DROP VIEW IF EXISTS {view}")
    op.drop_table("scene_builder_progress")
    op.drop_index("ix_node_observations_obs", "graph_node_observations")
    op.drop_table("graph_node_observations")
