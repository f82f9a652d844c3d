"""The builder's in-memory state, and how a (re)started builder rebuilds it from the store alone.

Restart rule: every observation up to ``progress.last_obs_id`` whose keyframe has an applied pose is
placed; the others wait. The applied pose of a keyframe is replayed from its pose rows in revision order:
it switches to a row that differs from the applied one by more than the move threshold (the builder
applies revisions one at a time with the same rule), so a restart sees exactly the poses the graph was
built with. Static fusion is order independent, so its components equal the stored nodes' member sets,
which gives back the node of each object; tracks are found by (agent, instance, camera, segment).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from graph_store import scene_inputs as inputs
from graph_store import scene_reads
from urbansg.core.records import Box3
from graph_store.scene_inputs import BuilderProgress, ObservationRow
from urbansg.core.scenegraph_config import BuilderParams, SceneGraphConfig
from scenegraph.fusion import FusionState, StaticObservation
from scenegraph.labels import DYNAMIC, STATIC, canonical_label
from scenegraph.maplayer import KeyframeInfo, MapLayerState, semantic_histogram
from urbansg.core.records import LoopEdge
from urbansg.core.scene import Layer, TrackAttributes, attributes_dict
from scenegraph.roads import Intersection, IntersectionDiff, Road, RoadGraph
from scenegraph.tracks import DynamicObservation, Track, build_tracks
from urbansg.core.errors import InvariantError

TrackKey = tuple  # (agent, tracker instance id, camera)
SegmentKey = tuple  # (TrackKey, segment)


@dataclass
class BuilderState:
    progress: BuilderProgress
    fusion: FusionState
    node_of_object: dict[int, int] = field(default_factory=dict)  # fusion object id -> node id
    applied: dict[tuple, np.ndarray] = field(default_factory=dict)  # (agent, seq) -> applied T_world_keyframe
    pending: dict[tuple, list[StaticObservation]] = field(default_factory=dict)  # keyframe -> waiting observations
    dyn_keys_of_kf: dict[tuple, set] = field(default_factory=dict)
    # every dynamic observation read so far, by track key in obs_id order: a moved keyframe's tracks are rebuilt
    # from here instead of read back from the store (the store holds the same rows: restore() reads them all)
    dynamic_rows: dict[TrackKey, list[ObservationRow]] = field(default_factory=dict)
    # obs_id -> (the applied pose it was placed with, its world-frame observation): most rows of a rebuilt track
    # are on keyframes that did not move
    dynamic_world: dict[int, tuple[np.ndarray, DynamicObservation | None]] = field(default_factory=dict)
    track_nodes: dict[SegmentKey, tuple[int, tuple]] = field(default_factory=dict)  # -> (node id, stored fields)
    tracks: dict[SegmentKey, Track] = field(default_factory=dict)
    roads: RoadGraph | None = None
    intersection_node: dict[int, int] = field(default_factory=dict)  # algorithm id -> node id
    road_node: dict[int, int] = field(default_factory=dict)  # road id -> node id
    road_edges: dict[int, dict[str, tuple[int, int]]] = field(default_factory=dict)  # road node -> kind -> (edge, to)
    road_fields: dict[int, tuple] = field(default_factory=dict)  # road-layer node -> stored fields
    links: dict[int, tuple[int, int]] = field(default_factory=dict)  # node -> ('on' edge id, target node)
    map_layer: MapLayerState = field(default_factory=MapLayerState)
    agent_map: dict[str, str] = field(default_factory=dict)  # agent -> its map at progress.pose_revision


def moved(before: np.ndarray | None, after: np.ndarray, params: BuilderParams) -> bool:
    if before is None:
        return True
    dt = float(np.linalg.norm(after[:3, 3] - before[:3, 3]))
    cos = (np.trace(before[:3, :3].T @ after[:3, :3]) - 1) / 2
    return dt > params.move_threshold_m or math.acos(max(-1.0, min(1.0, cos))) > params.move_threshold_rad


def keyframe_maps(state: BuilderState, agent_map: dict[str, str], new_poses: dict) -> dict[tuple, str]:
    """The map of every keyframe that needs one now: those given a pose, and every applied keyframe of an
    agent whose map changed (a join); ``state.agent_map`` becomes ``agent_map``."""
    joined = {a for a, m in agent_map.items() if state.agent_map.get(a) != m}
    keys = set(new_poses) | ({k for k in state.applied if k[0] in joined} if joined else set())
    state.agent_map = dict(agent_map)
    return {k: agent_map[k[0]] for k in keys if k[0] in agent_map}


def replay_applied(history: dict, params: BuilderParams) -> dict[tuple, np.ndarray]:
    applied = {}
    for key, rows in history.items():
        for _, T in rows:
            if moved(applied.get(key), T, params):
                applied[key] = T
    return applied


def static_observation(o: ObservationRow, params: BuilderParams, points: dict | None = None) -> StaticObservation | None:
    """``points``: obs_id -> (N, 3) keyframe-frame points (``scene_inputs.static_points``), for point boxes."""
    label = canonical_label(o.label)
    if o.kind != "static" or label is None or label.layer != STATIC:
        return None
    box = o.box or Box3(tuple(o.position), (params.default_box_m,) * 3)
    return StaticObservation(o.obs_id, label.cls, box, o.keyframe, o.score, (points or {}).get(o.obs_id))


def remember_dynamic(state: BuilderState, o: ObservationRow) -> TrackKey | None:
    """Keep a dynamic observation with a tracker id under its track key (rows must come in obs_id order)."""
    if o.kind != "dynamic" or o.track_instance_id is None:
        return None
    key = (o.keyframe[0], o.track_instance_id, o.camera_id)
    state.dyn_keys_of_kf.setdefault(o.keyframe, set()).add(key)
    state.dynamic_rows.setdefault(key, []).append(o)
    return key


def dynamic_rows_of(state: BuilderState, keys) -> list[ObservationRow]:
    """The remembered observations of the track keys (what ``scene_inputs.dynamic_observations_of`` reads)."""
    return [o for key in sorted(keys) for o in state.dynamic_rows.get(key, ())]


@lru_cache(maxsize=None)
def _dynamic_class(text: str) -> str | None:
    """The canonical class of a detector label that makes a track (a few labels, read for every placement)."""
    label = canonical_label(text)
    return None if label is None or label.layer != DYNAMIC else label.cls


def dynamic_observation(o: ObservationRow, T: np.ndarray) -> DynamicObservation | None:
    cls = _dynamic_class(o.label)
    if o.kind != "dynamic" or o.track_instance_id is None or cls is None:
        return None
    world = T[:3, :3] @ np.asarray(o.position, dtype=float) + T[:3, 3]  # the world at observation time
    return DynamicObservation(o.keyframe[0], o.camera_id, o.track_instance_id, float(o.stamp or 0.0),
                              tuple(world.tolist()), cls, o.obs_id)


def _world_observations(state: BuilderState, rows: list[ObservationRow]) -> list[DynamicObservation]:
    """The rows whose keyframe has an applied pose, in the world; placed again only when that pose changed."""
    out = []
    for o in rows:
        T = state.applied.get(o.keyframe)
        if T is None:
            continue
        placed = state.dynamic_world.get(o.obs_id)
        if placed is None or placed[0] is not T:  # applied poses are replaced, never changed in place
            placed = (T, dynamic_observation(o, T))
            state.dynamic_world[o.obs_id] = placed
        if placed[1] is not None:
            out.append(placed[1])
    return out


def tracks_of(state: BuilderState, keys) -> list[Track]:
    """Every segment of the track keys, from their remembered observations at the applied poses."""
    return list(build_tracks(_world_observations(state, dynamic_rows_of(state, keys))).tracks)


def track_fields(t: Track) -> tuple:
    """(label, position, attributes, members): what a track node stores; compared to skip no-op versions."""
    parked = t.state == "parked"
    # a parked car is where it stands (median); a moving one where it was last seen
    pos = np.median(t.positions, axis=0) if parked else t.positions[-1]
    agent, instance, camera = t.key
    attributes = TrackAttributes(parked, agent, camera, int(instance), int(t.segment), float(t.motion_m),
                                 len(t.obs_ids), float(t.stamps[0]), float(t.stamps[-1]))
    return t.label, tuple(float(v) for v in pos), attributes_dict(attributes), frozenset(int(o) for o in t.obs_ids)


def restore(store, config: SceneGraphConfig) -> BuilderState:
    params = config.builder
    with store.read() as conn:
        progress = inputs.read_progress(conn) or BuilderProgress(0, 0, 0)
        applied = replay_applied(inputs.keyframe_pose_history(conn, progress.pose_revision), params)
        agent_map = inputs.agent_maps(conn, progress.pose_revision)
        static = inputs.observations_after(conn, 0, until_obs_id=progress.last_obs_id, kind="static")
        static_points = (inputs.static_points(conn, [o.obs_id for o in static], config.fusion.max_points_per_observation)
                         if config.fusion.box_from_points else {})
        dynamic = inputs.observations_after(conn, 0, until_obs_id=progress.last_obs_id, kind="dynamic")
        members = inputs.current_members(conn, "static")
        track_members = inputs.current_members(conn, "dynamic")
        # nodes imported as a prior map (urbansg import dsg) are not the builder's: it never restores or changes them
        nodes = [n for n in scene_reads.nodes_as_of(conn) if not n.attributes.get("imported")]
        edges = inputs.current_edges(conn, ("on",))
        map_edges = inputs.current_edges(conn, ("odometry", "loop"))
        loops = inputs.loop_edges_between(conn, 0, progress.pose_revision)
        every_intersection_id = inputs.max_attribute(conn, "road", "intersection", "intersection_id")
        every_road_id = inputs.max_attribute(conn, "road", "road", "road_id")
        road_edges = inputs.current_edges(conn, ("road_from", "road_to"))
    state = BuilderState(progress, FusionState(config.fusion), applied=applied, agent_map=agent_map)
    _restore_static(state, static, members, params, static_points)
    _restore_tracks(state, dynamic, [n for n in nodes if n.layer == Layer.DYNAMIC], track_members)
    _restore_roads(state, [n for n in nodes if n.layer == Layer.ROAD], road_edges, every_intersection_id, every_road_id)
    state.links = {src: (eid, dst) for eid, src, dst, _ in edges}
    _restore_map(state.map_layer, [n for n in nodes if n.layer == Layer.MAP], map_edges, loops)
    return state


def keyframe_infos(rows: dict) -> dict[tuple, KeyframeInfo]:
    """KeyframeInfo from ``scene_inputs.keyframe_rows``."""
    return {k: KeyframeInfo(k, stamp, n, semantic_histogram(labels)) for k, (stamp, n, labels, *_) in rows.items()}


def _restore_map(m: MapLayerState, nodes, edges, loops: list[LoopEdge]) -> None:
    key_of = {}
    for n in nodes:
        key = (n.typed.agent_id, int(n.typed.seq))
        m.node_of[key] = n.node_id
        key_of[n.node_id] = key
    for agent_id, seqs in _group_seqs(m.node_of).items():
        m.seqs[agent_id] = seqs
    for eid, src, dst, kind in edges:
        if kind == "odometry":
            m.odometry_edge[key_of[src]] = (eid, key_of[dst][1])
    linked = {(key_of[src], key_of[dst]) for _, src, dst, kind in edges if kind == "loop"}
    for loop in loops:
        if (loop.source, loop.target) in linked:
            m.loops.add(loop.edge_id)
        else:
            m.pending_loops[loop.edge_id] = loop


def _group_seqs(node_of: dict) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for agent_id, seq in node_of:
        out.setdefault(agent_id, []).append(seq)
    return {a: sorted(s) for a, s in out.items()}


def _restore_static(state: BuilderState, rows: list[ObservationRow], members: dict[int, frozenset],
                    params: BuilderParams, points: dict | None = None) -> None:
    state.fusion.set_poses(state.applied)
    state.fusion.assign_maps({k: state.agent_map[k[0]] for k in state.applied if k[0] in state.agent_map})
    obs = [s for s in (static_observation(o, params, points) for o in rows) if s is not None]
    placed = [s for s in obs if s.keyframe in state.applied]
    for s in obs:
        if s.keyframe not in state.applied:
            state.pending.setdefault(s.keyframe, []).append(s)
    state.fusion.add_observations(placed)
    by_members = {m: n for n, m in members.items()}
    for fid, obj in state.fusion.objects.items():
        if obj.members not in by_members:
            raise InvariantError(f"the stored static layer does not match its observations (object of "
                                 f"{len(obj.members)} observations, first {min(obj.members)}): rebuild the graph")
        state.node_of_object[fid] = by_members[obj.members]


def _restore_tracks(state: BuilderState, rows: list[ObservationRow], nodes, members: dict[int, frozenset]) -> None:
    for o in rows:
        remember_dynamic(state, o)
    for t in tracks_of(state, state.dynamic_rows):
        state.tracks[(t.key, t.segment)] = t
    for n in nodes:
        a = n.attributes
        key = ((a["agent_id"], int(a["instance"]), a["camera"]), int(a["segment"]))
        state.track_nodes[key] = (n.node_id, (n.label, tuple(n.position), a, members.get(n.node_id, frozenset())))


def _restore_roads(state: BuilderState, nodes, edges, max_intersection_id: int | None,
                   max_road_id: int | None) -> None:
    intersections, roads = {}, {}
    next_road_id = (max_road_id or 0) + 1
    for n in sorted(nodes, key=lambda n: n.node_id):
        a = n.attributes
        state.road_fields[n.node_id] = (tuple(n.position), a)
        t = n.typed
        if n.kind == "intersection":
            state.intersection_node[t.intersection_id] = n.node_id
            intersections[t.intersection_id] = Intersection(t.intersection_id, tuple(n.position), t.n_turn_points,
                                                            t.agents)
        else:
            road_id = t.road_id
            if "road_id" not in a:  # written before roads had ids (schema < 0007): the next sync stores one
                road_id, next_road_id = next_road_id, next_road_id + 1
            state.road_node[int(road_id)] = n.node_id
            roads[int(road_id)] = Road(int(road_id), t.ends, t.length_m, np.array(t.polyline, dtype=float),
                                       t.traversals, t.agents)
    for eid, src, dst, kind in edges:
        state.road_edges.setdefault(src, {})[kind] = (eid, dst)
    if intersections or roads or max_intersection_id is not None or max_road_id is not None:
        empty = IntersectionDiff((), {}, (), {}, ())
        state.roads = RoadGraph(intersections, roads, np.zeros((0, 3)), (), empty, (), (),
                                {"next_id": (max_intersection_id or 0) + 1, "next_road_id": next_road_id})
