"""What the scene-graph builder reads from the store, and its progress marker (plain SQL, both backends).

Observations and pose revisions are read in id order. That is complete because each has a single
writer whose transactions are serialised (ingest for observations, the SLAM worker for pose
revisions), so ids commit in the order they were drawn. The progress row is written inside the
builder's graph-revision transaction (``writer.conn``), so graph and progress never disagree.
"""
from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import sqlalchemy as sa

from graph_store.columns import POSE_FIELDS, pose_from_row
from urbansg.core.records import Box3, LoopEdge

_OBS_COLUMNS = ("obs_id, agent_id, keyframe_seq, kind, label, score, camera_id, track_instance_id, obs_stamp, "
                "x, y, z, box_cx, box_cy, box_cz, box_sx, box_sy, box_sz, box_qw, box_qx, box_qy, box_qz")
_WORLD = ", ".join(f"p.world_{n}" for n in POSE_FIELDS)


@dataclass(frozen=True)
class ObservationRow:
    obs_id: int
    keyframe: tuple[str, int]  # (agent_id, seq)
    kind: str  # static | dynamic
    label: str  # as the detector wrote it
    score: float
    camera_id: str
    track_instance_id: int | None
    stamp: float | None
    position: tuple[float, float, float]  # keyframe frame
    box: Box3 | None  # keyframe frame


@dataclass(frozen=True)
class BuilderProgress:
    pose_revision: int  # every pose revision up to this one is reflected in the graph
    last_obs_id: int  # every observation up to this id has been read (placed, or waiting for a pose)
    graph_revision: int


def _obs(r) -> ObservationRow:
    box = None if r.box_cx is None else Box3((r.box_cx, r.box_cy, r.box_cz), (r.box_sx, r.box_sy, r.box_sz),
                                             (r.box_qw, r.box_qx, r.box_qy, r.box_qz))
    return ObservationRow(int(r.obs_id), (r.agent_id, int(r.keyframe_seq)), r.kind, r.label, float(r.score),
                          r.camera_id or "", None if r.track_instance_id is None else int(r.track_instance_id),
                          r.obs_stamp, (r.x, r.y, r.z), box)


def observations_after(conn: sa.Connection, after_obs_id: int, limit: int | None = None,
                       until_obs_id: int | None = None, kind: str | None = None) -> list[ObservationRow]:
    """Observations with ``after_obs_id < obs_id [<= until_obs_id]`` in id order."""
    where = "obs_id > :after" + ("" if until_obs_id is None else " AND obs_id <= :until")
    where += "" if kind is None else " AND kind = :kind"
    tail = "" if limit is None else " LIMIT :limit"
    rows = conn.execute(sa.text(f"SELECT {_OBS_COLUMNS} FROM observations WHERE {where} ORDER BY obs_id{tail}"),
                        {"after": after_obs_id, "until": until_obs_id, "kind": kind, "limit": limit}).all()
    return [_obs(r) for r in rows]


def dynamic_observations_of(conn: sa.Connection, keys, until_obs_id: int) -> list[ObservationRow]:
    """Dynamic observations of the track keys (agent, tracker instance, camera) read so far."""
    keys = set(keys)
    if not keys:
        return []
    rows = conn.execute(sa.text(
        f"SELECT {_OBS_COLUMNS} FROM observations WHERE kind = 'dynamic' AND obs_id <= :until "
        "AND agent_id IN :agents AND track_instance_id IN :instances ORDER BY obs_id").bindparams(
        sa.bindparam("agents", expanding=True), sa.bindparam("instances", expanding=True)),
        {"until": until_obs_id, "agents": sorted({k[0] for k in keys}), "instances": sorted({k[1] for k in keys})}).all()
    out = [_obs(r) for r in rows]
    return [o for o in out if (o.keyframe[0], o.track_instance_id, o.camera_id) in keys]


def pose_revisions_after(conn: sa.Connection, after: int) -> list[int]:
    rows = conn.execute(sa.text("SELECT revision FROM pose_revisions WHERE revision > :a ORDER BY revision"),
                        {"a": after}).all()
    return [int(r.revision) for r in rows]


def keyframe_poses_changed(conn: sa.Connection, after: int, until: int) -> dict[tuple[str, int], np.ndarray]:
    """T_world_keyframe of every keyframe changed in a pose revision in (after, until]: the newest row each."""
    rows = conn.execute(sa.text(
        f"SELECT p.agent_id, p.seq, p.revision, {_WORLD} FROM keyframe_poses p "
        "WHERE p.revision > :a AND p.revision <= :u ORDER BY p.agent_id, p.seq, p.revision"),
        {"a": after, "u": until}).all()
    return {(r.agent_id, int(r.seq)): pose_from_row(r, "world") for r in rows}  # later rows overwrite earlier


def agent_maps(conn: sa.Connection, until: int) -> dict[str, str]:
    """agent -> the map it was in at pose revision ``until`` (its newest row up to then)."""
    rows = conn.execute(sa.text(
        "SELECT a.agent_id, a.map_id FROM pose_revision_agents a JOIN (SELECT agent_id, max(revision) AS r "
        "FROM pose_revision_agents WHERE revision <= :u GROUP BY agent_id) m "
        "ON a.agent_id = m.agent_id AND a.revision = m.r"), {"u": until}).all()
    return {r.agent_id: r.map_id for r in rows}


def keyframe_pose_history(conn: sa.Connection, until: int) -> dict[tuple[str, int], list[tuple[int, np.ndarray]]]:
    """Every pose row up to ``until``, per keyframe in revision order (a restarted builder replays them)."""
    rows = conn.execute(sa.text(
        f"SELECT p.agent_id, p.seq, p.revision, {_WORLD} FROM keyframe_poses p WHERE p.revision <= :u "
        "ORDER BY p.agent_id, p.seq, p.revision"), {"u": until}).all()
    out: dict[tuple[str, int], list] = defaultdict(list)
    for r in rows:
        out[(r.agent_id, int(r.seq))].append((int(r.revision), pose_from_row(r, "world")))
    return dict(out)


def trajectories(conn: sa.Connection, as_of: int) -> dict[str, np.ndarray]:
    """agent -> (N, 3) world positions of its keyframes in seq order, as of pose revision ``as_of``."""
    rows = conn.execute(sa.text(
        "SELECT p.agent_id, p.seq, p.world_tx, p.world_ty, p.world_tz FROM keyframe_poses p JOIN "
        "(SELECT agent_id, seq, max(revision) AS r FROM keyframe_poses WHERE revision <= :u GROUP BY agent_id, seq) m "
        "ON p.agent_id = m.agent_id AND p.seq = m.seq AND p.revision = m.r ORDER BY p.agent_id, p.seq"),
        {"u": as_of}).all()
    by_agent: dict[str, list] = defaultdict(list)
    for r in rows:
        by_agent[r.agent_id].append((r.world_tx, r.world_ty, r.world_tz))
    return {a: np.array(p, dtype=np.float64) for a, p in by_agent.items()}


def current_members(conn: sa.Connection, layer: str) -> dict[int, frozenset]:
    rows = conn.execute(sa.text(
        "SELECT m.node_id, m.obs_id FROM graph_node_observations m JOIN graph_nodes n ON n.node_id = m.node_id "
        "WHERE m.valid_to IS NULL AND n.layer = :layer"), {"layer": layer}).all()
    out: dict[int, set] = defaultdict(set)
    for r in rows:
        out[int(r.node_id)].add(int(r.obs_id))
    return {n: frozenset(s) for n, s in out.items()}


def current_edges(conn: sa.Connection, kinds) -> list[tuple[int, int, int, str]]:
    """(edge_id, source, target, kind) of the current edges of the given kinds."""
    rows = conn.execute(sa.text("SELECT edge_id, source, target, kind FROM graph_edges WHERE valid_to IS NULL "
                                "AND kind IN :kinds ORDER BY edge_id").bindparams(sa.bindparam("kinds", expanding=True)),
                        {"kinds": list(kinds)}).all()
    return [(int(r.edge_id), int(r.source), int(r.target), r.kind) for r in rows]


def max_attribute(conn: sa.Connection, layer: str, kind: str, name: str) -> int | None:
    """Largest integer attribute ``name`` over every version ever of the nodes of a layer and kind."""
    rows = conn.execute(sa.text("SELECT v.attributes FROM graph_node_versions v JOIN graph_nodes n "
                                "ON n.node_id = v.node_id WHERE n.layer = :l AND n.kind = :k"),
                        {"l": layer, "k": kind}).all()
    values = [(r.attributes if isinstance(r.attributes, dict) else json.loads(r.attributes or "{}")).get(name)
              for r in rows]
    return max((int(v) for v in values if v is not None), default=None)


def event_counts(conn: sa.Connection, revisions, map_layer: bool = False) -> dict[str, int]:
    """Events by kind in ``revisions``: those of the map layer (keyframe nodes) or of every other layer."""
    revisions = list(revisions)
    if not revisions:
        return {}
    on_map = ("EXISTS (SELECT 1 FROM graph_event_nodes en JOIN graph_nodes n ON n.node_id = en.node_id "
              "WHERE en.event_id = e.event_id AND n.layer = 'map')")
    rows = conn.execute(sa.text(f"SELECT e.kind, count(*) AS n FROM graph_events e WHERE e.revision IN :r "
                                f"AND {'' if map_layer else 'NOT '}{on_map} GROUP BY e.kind")
                        .bindparams(sa.bindparam("r", expanding=True)), {"r": revisions}).all()
    return {r.kind: int(r.n) for r in rows}


def read_progress(conn: sa.Connection) -> BuilderProgress | None:
    row = conn.execute(sa.text("SELECT pose_revision, last_obs_id, graph_revision FROM scene_builder_progress "
                               "WHERE singleton = 1")).first()
    return None if row is None else BuilderProgress(int(row.pose_revision), int(row.last_obs_id),
                                                    int(row.graph_revision))


def write_progress(conn: sa.Connection, progress: BuilderProgress) -> None:
    """Upsert the singleton row, in the caller's transaction."""
    params = {"p": progress.pose_revision, "o": progress.last_obs_id, "g": progress.graph_revision}
    exists = conn.execute(sa.text("SELECT count(*) FROM scene_builder_progress WHERE singleton = 1")).scalar_one()
    if exists:
        conn.execute(sa.text("UPDATE scene_builder_progress SET pose_revision = :p, last_obs_id = :o, "
                             "graph_revision = :g WHERE singleton = 1"), params)
    else:
        conn.execute(sa.text("INSERT INTO scene_builder_progress (singleton, pose_revision, last_obs_id, "
                             "graph_revision) VALUES (1, :p, :o, :g)"), params)


def current_graph_revision(conn: sa.Connection) -> int:
    return int(conn.execute(sa.text("SELECT coalesce(max(revision), 0) FROM graph_revisions")).scalar_one())


def keyframe_rows(conn: sa.Connection, keys, with_scans: bool = False) -> dict[tuple[str, int], tuple]:
    """(agent, seq) -> (stamp, n_points, scan_labels bytes or None[, scan_xyzi bytes]) for the given keyframes."""
    by_agent: dict[str, list[int]] = defaultdict(list)
    for agent_id, seq in keys:
        by_agent[agent_id].append(int(seq))
    scan = ", scan_xyzi" if with_scans else ""
    out = {}
    for agent_id, seqs in by_agent.items():
        rows = conn.execute(sa.text(f"SELECT seq, stamp, n_points, scan_labels{scan} FROM keyframes "
                                    "WHERE agent_id = :a AND seq IN :s").bindparams(sa.bindparam("s", expanding=True)),
                            {"a": agent_id, "s": seqs}).all()
        for r in rows:
            labels = None if r.scan_labels is None else bytes(r.scan_labels)
            extra = (bytes(r.scan_xyzi),) if with_scans else ()
            out[(agent_id, int(r.seq))] = (float(r.stamp), int(r.n_points), labels, *extra)
    return out


def loop_edges_between(conn: sa.Connection, after: int, until: int) -> list[LoopEdge]:
    """The loop closures accepted in pose revisions (after, until], in edge order."""
    from graph_store.slam_tables import loop_edge_of_row

    rows = conn.execute(sa.text("SELECT * FROM slam_loop_edges WHERE revision > :a AND revision <= :u "
                                "ORDER BY edge_id"), {"a": after, "u": until}).all()
    return [loop_edge_of_row(r) for r in rows]


def static_points(conn: sa.Connection, obs_ids, max_points: int = 400) -> dict[int, np.ndarray]:
    """obs_id -> (N, 3) float32 points in the keyframe frame, for the static observations that carry points;
    more than ``max_points`` are thinned evenly (what the fusion keeps), read 1000 rows at a time."""
    ids = sorted({int(o) for o in obs_ids})
    out: dict[int, np.ndarray] = {}
    for start in range(0, len(ids), 1000):
        rows = conn.execute(sa.text(
            "SELECT obs_id, points_xyzi FROM observations WHERE obs_id IN :ids AND points_xyzi IS NOT NULL").bindparams(
            sa.bindparam("ids", expanding=True)), {"ids": ids[start:start + 1000]}).all()
        for r in rows:
            pts = np.frombuffer(bytes(r.points_xyzi), dtype="<f4").reshape(-1, 4)[:, :3]
            if len(pts) > max_points > 0:
                pts = pts[np.linspace(0, len(pts) - 1, max_points).round().astype(int)]
            if len(pts):
                out[int(r.obs_id)] = np.array(pts)
    return out
