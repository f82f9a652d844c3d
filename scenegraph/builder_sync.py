"""Turning the algorithms' results into store verbs on one graph revision (``GraphRevisionWriter``).

Every function stages only what changed and returns the node ids it touched, so the writes of a
revision scale with the change. Static objects: FusionDiff events map one to one to the verbs.
Tracks: one node per (agent, instance, camera, segment). Roads: intersection nodes keep their node
through ``build_road_graph``'s stable ids (a move is a 'retransform'); road nodes by the stable road id, with a
'road_from' edge to ends[0] and a 'road_to' edge to ends[1] where those are intersections (a dead end has one).
Map: one node per keyframe with an applied pose; a new applied pose is a 'retransform'.
"""
from __future__ import annotations

import bisect

import numpy as np

from scenegraph.builder_state import BuilderState, track_fields
from urbansg.core.scene import IntersectionAttributes, Layer, RoadAttributes, StaticObjectAttributes, attributes_dict
from urbansg.core.scenegraph_config import TrackParams
from scenegraph.identity import FusedObject, FusionDiff
from scenegraph.links import RoadLinker
from scenegraph.maplayer import keyframe_fields, neighbours
from scenegraph.roads import RoadGraph
from scenegraph.track_links import link_many
from scenegraph.tracks import Track


class LazyRevision:
    """A graph revision opened on first use, so a step with nothing to change writes no revision."""

    def __init__(self, conn, writer_cls, cause_kind: str, cause_ref: str, pose_revision: int | None):
        self._args = (conn, cause_kind, cause_ref, pose_revision)
        self._cls = writer_cls
        self._writer = None
        self._prefetch: set[int] = set()
        self._flushed: tuple[int | None] | None = None

    @property
    def w(self):
        if self._writer is None:
            self._writer = self._cls(*self._args)
            self._writer.prefetch(self._prefetch)
        return self._writer

    def prefetch(self, node_ids) -> None:
        """Current versions to load in one query, if and when the revision opens."""
        if self._writer is None:
            self._prefetch.update(node_ids)
        else:
            self._writer.prefetch(node_ids)

    @property
    def opened(self) -> bool:
        return self._writer is not None

    def flush(self) -> int | None:
        """Write the staged changes (once; later calls return the same revision)."""
        if self._flushed is None:
            self._flushed = (self._writer.flush() if self._writer is not None else None,)
        return self._flushed[0]


def _static_fields(obj: FusedObject) -> dict:
    attributes = StaticObjectAttributes(len(obj.members), obj.n_keyframes, bool(obj.confirmed), float(obj.existence),
                                        {c: float(w) for c, w in obj.votes})
    return {"label": obj.label, "position": obj.position, "box": obj.box3, "attributes": attributes_dict(attributes)}


def write_fusion_diff(rev: LazyRevision, diff: FusionDiff, state: BuilderState) -> set[int]:
    """Stage the diff's events; returns the node ids that now exist and changed."""
    if not diff.events:
        return set()
    rev.prefetch([state.node_of_object[f] for f in (*diff.objects, *diff.removed) if f in state.node_of_object])
    node_of, w = state.node_of_object, rev.w
    for e in diff.events:
        obj = diff.objects.get(e.object_id)
        if e.kind == "create":
            node_of[e.object_id] = w.create_node(Layer.STATIC, obj.label, **_static_fields(obj))
        elif e.kind == "update":
            w.update_node(node_of[e.object_id], **_static_fields(obj))
        elif e.kind == "retransform":
            w.retransform_node(node_of[e.object_id], position=obj.position, box=obj.box3)
        elif e.kind == "merge":
            w.merge_nodes(node_of[e.object_id], [node_of[a] for a in e.others], **_static_fields(obj))
        elif e.kind == "split":
            parts = [_static_fields(diff.objects[p]) for p in (e.object_id, *e.others)]
            for fid, nid in zip(e.others, w.split_node(node_of[e.object_id], parts)[1:]):
                node_of[fid] = nid
        elif e.kind == "delete":
            w.delete_node(node_of[e.object_id])
    for fid in diff.removed:
        state.links.pop(node_of.pop(fid), None)  # the writer ends the edges of ended nodes
    changed = set()
    for e in diff.events:
        for fid in (e.object_id, *e.others):
            if fid in diff.objects and fid in node_of:
                changed.add(node_of[fid])
                if e.kind != "retransform":
                    w.set_members(node_of[fid], diff.objects[fid].members)
    return changed


def sync_tracks(rev: LazyRevision, keys: set, tracks: list[Track], state: BuilderState) -> set[int]:
    """Replace the tracks of ``keys`` by ``tracks`` (all segments of those keys, rebuilt)."""
    new = {(t.key, t.segment): t for t in tracks}
    old = {sk for sk in state.track_nodes if sk[0] in keys}
    changed: set[int] = set()
    for sk in sorted(old - set(new)):
        node_id, _ = state.track_nodes.pop(sk)
        state.tracks.pop(sk, None)
        rev.w.delete_node(node_id)
        state.links.pop(node_id, None)
    if old & set(new):
        rev.prefetch([state.track_nodes[sk][0] for sk in old & set(new)])
    for sk in sorted(new):
        t, fields = new[sk], track_fields(new[sk])
        state.tracks[sk] = t
        if sk in state.track_nodes and state.track_nodes[sk][1] == fields:
            continue
        label, position, attributes, members = fields
        if sk not in state.track_nodes:
            node_id = rev.w.create_node(Layer.DYNAMIC, label, position=position, label=label, attributes=attributes)
            o_members = None
        else:
            node_id, (o_label, _, o_attributes, o_members) = state.track_nodes[sk]
            same = (o_label, o_members) == (label, members) and _same_but_motion(o_attributes, attributes)
            rev.w.update_node(node_id, event_kind="retransform" if same else "update", position=position,
                              label=label, attributes=attributes)
        if members != o_members:  # an unchanged set would only make the writer read the stored one back
            rev.w.set_members(node_id, members)
        state.track_nodes[sk] = (node_id, fields)
        changed.add(node_id)
    return changed


def _same_but_motion(a: dict, b: dict) -> bool:
    """A pose change moves a track (and can change its extent) without changing what it is."""
    skip = {"motion_m", "parked"}
    return {k: v for k, v in a.items() if k not in skip} == {k: v for k, v in b.items() if k not in skip}


def _intersection_fields(i) -> tuple:
    return tuple(i.position), attributes_dict(IntersectionAttributes(i.intersection_id, i.n_turn_points,
                                                                     tuple(i.agents)))


def _road_fields(r) -> tuple:
    line = np.asarray(r.polyline, dtype=float)
    attributes = RoadAttributes(int(r.road_id), r.kind, tuple(None if e is None else int(e) for e in r.ends),
                                float(r.length_m), int(r.traversals), tuple(r.agents),
                                tuple(tuple(p) for p in line.tolist()))
    return tuple(float(v) for v in line[len(line) // 2]), attributes_dict(attributes)


_GEOMETRY = ("polyline", "length_m")


def _sync_road_edges(rev: LazyRevision, node_id: int, ends: tuple, state: BuilderState) -> None:
    """'road_from' to ends[0], 'road_to' to ends[1]: replace the edges whose intersection changed."""
    edges = state.road_edges.setdefault(node_id, {})
    for kind, end in zip(("road_from", "road_to"), ends):
        target = None if end is None else state.intersection_node[end]
        if kind in edges and edges[kind][1] == target:
            continue
        if kind in edges:  # a no-op when the old intersection ended in this revision (its edges end with it)
            rev.w.remove_edge(edges.pop(kind)[0])
        if target is not None:
            edges[kind] = (rev.w.add_edge(node_id, target, kind), target)


def sync_roads(rev: LazyRevision, graph: RoadGraph, state: BuilderState) -> bool:
    """Stage the road layer of ``graph``; returns whether anything changed."""
    changed, inode = False, state.intersection_node
    rev.prefetch([*inode.values(), *state.road_node.values()])
    for road_id in graph.roads_removed:  # before the intersections: a road may end with its intersection
        node_id = state.road_node.pop(road_id)
        rev.w.delete_node(node_id)
        state.road_fields.pop(node_id)
        state.road_edges.pop(node_id, None)
        changed = True
    for iid in graph.diff.deleted:
        node_id = inode.pop(iid)
        rev.w.delete_node(node_id)
        state.road_fields.pop(node_id)
        changed = True
    for iid, i in graph.intersections.items():
        position, attributes = _intersection_fields(i)
        if iid not in inode:
            inode[iid] = rev.w.create_node(Layer.ROAD, "intersection", position=position, label="intersection",
                                       attributes=attributes)
        elif state.road_fields[inode[iid]] == (position, attributes):
            continue
        elif iid in graph.diff.moved:
            old, new = graph.diff.moved[iid]
            rev.w.update_node(inode[iid], event_kind="retransform", position=position, attributes=attributes,
                          details={"from": list(old), "to": list(new)})
        else:
            rev.w.update_node(inode[iid], position=position, attributes=attributes)
        state.road_fields[inode[iid]] = (position, attributes)
        changed = True
    for road_id, r in graph.roads.items():
        position, attributes = _road_fields(r)
        node_id = state.road_node.get(road_id)
        if node_id is None:
            node_id = rev.w.create_node(Layer.ROAD, "road", position=position, label="road", attributes=attributes)
            state.road_node[road_id] = node_id
        elif state.road_fields[node_id] == (position, attributes):
            continue
        else:
            old = state.road_fields[node_id][1]
            # the same street, moved by a pose revision or driven further: a retransform, like an intersection's
            same = {k: v for k, v in old.items() if k not in _GEOMETRY} == \
                {k: v for k, v in attributes.items() if k not in _GEOMETRY}
            rev.w.update_node(node_id, event_kind="retransform" if same else "update", position=position,
                              attributes=attributes)
        _sync_road_edges(rev, node_id, r.ends, state)
        state.road_fields[node_id] = (position, attributes)
        changed = True
    state.roads = graph
    return changed


def _target_node(state: BuilderState, link) -> int | None:
    if link is None:
        return None
    return state.intersection_node.get(link.target) if link.kind == "intersection" else state.road_node.get(link.target)


def sync_links(rev: LazyRevision, node_ids: set[int], state: BuilderState, params: TrackParams) -> int:
    """Re-decide the 'on' edge of the given static and track nodes; returns the number of edges changed."""
    if state.roads is None or not node_ids:
        return 0
    statics = {nid: fid for fid, nid in state.node_of_object.items() if nid in node_ids}
    track_of = {state.track_nodes[sk][0]: t for sk, t in state.tracks.items()
                if sk in state.track_nodes and state.track_nodes[sk][0] in node_ids}
    objects = state.fusion.objects
    order = sorted(statics)
    targets = dict(zip(order, (_target_node(state, link) for link in
                               RoadLinker(state.roads, params).link([objects[statics[n]].position for n in order]))))
    track_nodes = list(track_of)
    for nid, link in zip(track_nodes, link_many([track_of[n] for n in track_nodes], state.roads, params)):
        targets[nid] = _target_node(state, link)
    n = 0
    for nid in sorted(targets):
        old = state.links.get(nid)
        if (old[1] if old else None) == targets[nid]:
            continue
        if old:
            rev.w.remove_edge(old[0])
            del state.links[nid]
        if targets[nid] is not None:
            state.links[nid] = (rev.w.add_edge(nid, targets[nid], "on"), targets[nid])
        n += 1
    return n


def sync_map(rev: LazyRevision, new_poses: dict, infos: dict, loops: list, state: BuilderState) -> int:
    """Stage keyframe nodes for ``new_poses`` (create or retransform), their odometry edges, and loop edges.

    ``infos``: KeyframeInfo of the keyframes that have no node yet; ``loops``: LoopEdges newly accepted.
    Returns the number of keyframe nodes written.
    """
    m = state.map_layer
    rev.prefetch([m.node_of[k] for k in new_poses if k in m.node_of])
    for key in sorted(new_poses):
        T = new_poses[key]
        if key in m.node_of:
            rev.w.retransform_node(m.node_of[key], position=T[:3, 3])
            continue
        position, attributes = keyframe_fields(infos[key], T)
        m.node_of[key] = rev.w.create_node(Layer.MAP, "keyframe", position=position, label="keyframe",
                                           attributes=attributes)
        _link_odometry(rev, key, m)
    for loop in [*m.pending_loops.values(), *loops]:
        if loop.target in m.node_of and loop.source in m.node_of:
            rev.w.add_edge(m.node_of[loop.source], m.node_of[loop.target], "loop",
                           {"slam_edge_id": loop.edge_id, "kind": loop.kind, "inter_agent": loop.inter_agent})
            m.loops.add(loop.edge_id)
            m.pending_loops.pop(loop.edge_id, None)
        else:  # a loop to a keyframe the builder has not placed yet: linked when it is
            m.pending_loops[loop.edge_id] = loop
    return len(new_poses)


def _link_odometry(rev: LazyRevision, key, m) -> None:
    """Chain a new keyframe node between its agent's neighbours by seq (replacing their direct edge)."""
    agent_id, seq = key
    seqs = m.seqs.setdefault(agent_id, [])
    below, above = neighbours(seqs, seq)
    if below is not None and (agent_id, below) in m.odometry_edge:
        edge_id, to_seq = m.odometry_edge[(agent_id, below)]
        if to_seq == above:
            rev.w.remove_edge(edge_id)
            del m.odometry_edge[(agent_id, below)]
    if below is not None:
        m.odometry_edge[(agent_id, below)] = (rev.w.add_edge(m.node_of[(agent_id, below)], m.node_of[key],
                                                             "odometry"), seq)
    if above is not None:
        m.odometry_edge[key] = (rev.w.add_edge(m.node_of[key], m.node_of[(agent_id, above)], "odometry"), above)
    bisect.insort(seqs, seq)
