"""Everything a picture needs, read from a Store into plain frozen dataclasses and numpy arrays.

Two readers:
- ``scene_as_of(store, as_of)``: the graph as of one graph revision (what ``render_map`` draws);
- ``scene_history(store)``: every node and edge version, the events, pose history and loop closures
  (what the HTML viewer embeds, so its revision slider needs no database).
Poses as of graph revision R are those of the pose revision R was built from (``graph_revisions.pose_revision``);
with no revision given, the latest pose revision (the SLAM worker may be ahead of the builder).
Layers (docs/SCENEGRAPH.md): ``road`` (kinds ``intersection``, ``road``), ``static``, ``dynamic`` and, when the
builder writes it, ``map`` (kind ``keyframe``); nodes of any other layer are kept as ``other``.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from graph_store import slam_tables
from urbansg.core.records import GraphRevisionInfo, NodeVersion
from graph_store.scene_inputs import keyframe_pose_history
from graph_store.report_reads import all_edges, all_node_versions, loop_revisions
from urbansg.core.errors import ValidationError
from urbansg.core.geometry import yaw_from_quaternion

KNOWN_LAYERS = ("road", "static", "dynamic", "map")


@dataclass(frozen=True)
class PointLayer:
    """Nodes drawn as points: ids, ground-plane positions, one kind per node."""

    node_ids: np.ndarray  # (N,) int64
    xy: np.ndarray  # (N, 2) float64
    kinds: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.node_ids)


@dataclass(frozen=True)
class StaticObjects:
    node_ids: np.ndarray
    xy: np.ndarray
    classes: tuple[str, ...]
    size: np.ndarray  # (N, 3) box sides (zeros without a box)
    yaw: np.ndarray  # (N,) rad
    confirmed: np.ndarray | None = None  # (N,) bool: believed by the fusion (None: every one, older stores)

    def __len__(self) -> int:
        return len(self.node_ids)

    @property
    def believed(self) -> np.ndarray:
        return np.ones(len(self), bool) if self.confirmed is None else np.asarray(self.confirmed, bool)


@dataclass(frozen=True)
class Tracks:
    node_ids: np.ndarray
    xy: np.ndarray
    classes: tuple[str, ...]
    parked: np.ndarray  # (N,) bool
    agents: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.node_ids)


@dataclass(frozen=True)
class Road:
    node_id: int
    ends: tuple[int | None, int | None]  # intersection node ids (road_from, road_to)
    polyline: np.ndarray  # (M, 2)


@dataclass(frozen=True)
class AgentPoses:
    agent_id: str
    seqs: np.ndarray  # (N,) int64, ascending
    xyz: np.ndarray  # (N, 3) keyframe positions in the world


@dataclass(frozen=True)
class LoopClosure:
    edge_id: int
    target: tuple[str, int]  # (agent, seq)
    source: tuple[str, int]
    kind: str  # scancontext | proximity
    inter_agent: bool
    pose_revision: int  # accepted in this pose revision
    xy_target: tuple[float, float]
    xy_source: tuple[float, float]


@dataclass(frozen=True)
class SceneData:
    graph_revision: int  # the revision drawn (0: before any)
    current_revision: int
    pose_revision: int | None
    intersections: PointLayer
    roads: tuple[Road, ...]
    statics: StaticObjects
    tracks: Tracks
    map_keyframes: PointLayer  # kinds = agent ids
    other: PointLayer  # nodes of layers this module does not know
    agents: tuple[AgentPoses, ...]
    loops: tuple[LoopClosure, ...]
    links: tuple[tuple[int, int], ...] = ()  # 'on' edges (source node, target node)
    node_positions: dict[int, tuple[float, float]] = field(default_factory=dict)

    def counts(self) -> dict[str, int]:
        return {"intersections": len(self.intersections), "roads": len(self.roads), "static": int(self.statics.believed.sum()),
                "candidates": int((~self.statics.believed).sum()),
                "dynamic": len(self.tracks), "parked": int(self.tracks.parked.sum()), "map": len(self.map_keyframes),
                "other": len(self.other), "keyframes": sum(len(a.seqs) for a in self.agents),
                "loops": len(self.loops), "inter_agent_loops": sum(lp.inter_agent for lp in self.loops)}

    def bounds(self) -> tuple[float, float, float, float] | None:
        """xmin, ymin, xmax, ymax over everything drawn (None for an empty scene)."""
        parts = [self.intersections.xy, self.statics.xy, self.tracks.xy, self.map_keyframes.xy, self.other.xy,
                 *(r.polyline for r in self.roads), *(a.xyz[:, :2] for a in self.agents)]
        parts = [p for p in parts if len(p)]
        if not parts:
            return None
        xy = np.vstack(parts)
        return (float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()), float(xy[:, 1].max()))


# -- helpers ----------------------------------------------------------------------------------------
def check_revision(store, as_of: int | None) -> tuple[int, int]:
    """(revision to draw, current revision); a revision outside [1, current] is a ValidationError."""
    current = store.current_graph_revision()
    if as_of is None:
        return current, current
    if isinstance(as_of, bool) or not isinstance(as_of, (int, np.integer)):
        raise ValidationError("as_of", f"must be an integer graph revision, got {as_of!r}")
    if not 1 <= int(as_of) <= current:
        span = f"1..{current}" if current else "none: the store has no graph revision yet"
        raise ValidationError("as_of", f"graph revision {as_of} is out of range (revisions: {span})", out_of_range=True)
    return int(as_of), current


def pose_revision_of(revisions: list[GraphRevisionInfo], as_of: int) -> int | None:
    """The pose revision graph revision ``as_of`` was built from (carried forward over revisions without one)."""
    found = None
    for info in revisions:
        if info.revision > as_of:
            break
        if info.pose_revision is not None:
            found = info.pose_revision if found is None else max(found, info.pose_revision)
    return found


def effective_pose_revisions(revisions: list[GraphRevisionInfo]) -> list[int | None]:
    """``pose_revision_of`` for every revision in one pass (a long run has thousands of graph revisions)."""
    out, found = [], None
    for info in revisions:
        if info.pose_revision is not None:
            found = info.pose_revision if found is None else max(found, info.pose_revision)
        out.append(found)
    return out


def pose_history(store, until: int | None) -> dict[tuple[str, int], list[tuple[int, np.ndarray]]]:
    if until is None:
        return {}
    with store.read() as conn:
        return keyframe_pose_history(conn, until)


def _agent_poses(history: dict, until: int | None) -> tuple[AgentPoses, ...]:
    latest: dict[str, list[tuple[int, np.ndarray]]] = {}
    for (agent, seq), rows in history.items():
        rows = [T for rev, T in rows if until is None or rev <= until]
        if rows:
            latest.setdefault(agent, []).append((seq, rows[-1][:3, 3]))
    out = []
    for agent in sorted(latest):
        pairs = sorted(latest[agent], key=lambda p: p[0])
        out.append(AgentPoses(agent, np.array([s for s, _ in pairs], dtype=np.int64),
                              np.array([p for _, p in pairs], dtype=np.float64).reshape(-1, 3)))
    return tuple(out)


def _loops(store, agents: tuple[AgentPoses, ...], until: int | None) -> tuple[LoopClosure, ...]:
    if until is None:
        return ()
    where = {(a.agent_id, int(s)): tuple(a.xyz[i, :2]) for a in agents for i, s in enumerate(a.seqs)}
    accepted = loop_revisions(store)
    out = []
    for e in slam_tables.loop_edges(store):
        rev = accepted.get(e.edge_id)
        t, s = (e.target_agent, int(e.target_seq)), (e.source_agent, int(e.source_seq))
        if rev is None or rev > until or t not in where or s not in where:
            continue
        out.append(LoopClosure(e.edge_id, t, s, e.kind, e.target_agent != e.source_agent, rev, where[t], where[s]))
    return tuple(out)


def _points(nodes: list[NodeVersion], kind_of=lambda n: n.kind) -> PointLayer:
    return PointLayer(np.array([n.node_id for n in nodes], dtype=np.int64),
                      np.array([n.position[:2] for n in nodes], dtype=np.float64).reshape(-1, 2),
                      tuple(kind_of(n) for n in nodes))


def _statics(nodes: list[NodeVersion]) -> StaticObjects:
    size = [n.box.size if n.box is not None else (0.0, 0.0, 0.0) for n in nodes]
    yaw = [yaw_from_quaternion(n.box.quat_wxyz) if n.box is not None else 0.0 for n in nodes]
    return StaticObjects(np.array([n.node_id for n in nodes], dtype=np.int64),
                         np.array([n.position[:2] for n in nodes], dtype=np.float64).reshape(-1, 2),
                         tuple(n.kind for n in nodes), np.array(size, dtype=np.float64).reshape(-1, 3),
                         np.array(yaw, dtype=np.float64),
                         np.array([n.typed.confirmed is not False for n in nodes], dtype=bool))


def _tracks(nodes: list[NodeVersion]) -> Tracks:
    return Tracks(np.array([n.node_id for n in nodes], dtype=np.int64),
                  np.array([n.position[:2] for n in nodes], dtype=np.float64).reshape(-1, 2),
                  tuple(n.kind for n in nodes),
                  np.array([bool(n.typed.parked) for n in nodes], dtype=bool),
                  tuple(str(n.typed.agent_id) for n in nodes))


def road_polyline(node: NodeVersion, ends: tuple, position: dict) -> np.ndarray:
    """The stored polyline, else the straight line between the road's end intersections."""
    line = node.typed.polyline
    if line:
        return np.asarray(line, dtype=np.float64)[:, :2]
    pts = [position[e] for e in ends if e in position]
    return np.array(pts if len(pts) == 2 else [node.position[:2]], dtype=np.float64)


# -- the graph as of a revision ---------------------------------------------------------------------
def scene_as_of(store, as_of: int | None = None) -> SceneData:
    revision, current = check_revision(store, as_of)
    nodes = store.nodes_as_of(None if as_of is None else revision)
    edges = store.edges_as_of(None if as_of is None else revision)
    if as_of is None:
        latest = store.latest_pose_revision()
        pose_rev = None if latest is None else latest.revision
    else:
        pose_rev = pose_revision_of(store.graph_revisions(), revision)
    agents = _agent_poses(pose_history(store, pose_rev), pose_rev)
    by_layer: dict[str, list[NodeVersion]] = {}
    for n in nodes:
        key = n.layer if n.layer in KNOWN_LAYERS else "other"
        if n.layer == "road":
            key = "intersection" if n.kind == "intersection" else "road"
        by_layer.setdefault(key, []).append(n)
    position = {n.node_id: (float(n.position[0]), float(n.position[1])) for n in nodes}
    ends: dict[int, list] = {}
    for e in edges:
        if e.kind in ("road_from", "road_to"):
            ends.setdefault(e.source, [None, None])[0 if e.kind == "road_from" else 1] = e.target
    roads = tuple(Road(n.node_id, tuple(ends.get(n.node_id, (None, None))),
                       road_polyline(n, tuple(ends.get(n.node_id, ())), position))
                  for n in by_layer.get("road", []))
    return SceneData(
        graph_revision=revision, current_revision=current, pose_revision=pose_rev,
        intersections=_points(by_layer.get("intersection", [])), roads=roads,
        statics=_statics(by_layer.get("static", [])), tracks=_tracks(by_layer.get("dynamic", [])),
        map_keyframes=_points(by_layer.get("map", []), lambda n: str(n.typed.agent_id) if n.typed is not None else ""),
        other=_points(by_layer.get("other", []), lambda n: f"{n.layer}/{n.kind}"),
        agents=agents, loops=_loops(store, agents, pose_rev),
        links=tuple((e.source, e.target) for e in edges if e.kind == "on"), node_positions=position)



@dataclass(frozen=True)
class PoseSample:
    agent_id: str
    seq: int
    pose_revision: int
    x: float
    y: float


@dataclass(frozen=True)
class SceneHistory:
    revisions: tuple[GraphRevisionInfo, ...]
    latest_pose_revision: int | None
    versions: tuple[NodeVersion, ...]
    edges: tuple[tuple, ...]
    events: tuple
    poses: tuple[PoseSample, ...]  # per keyframe, its pose at each shown pose revision where it moved
    loops: tuple[tuple, ...]  # (edge_id, target_agent, target_seq, source_agent, source_seq, kind, pose_rev, joined)
    agents: tuple[str, ...]


def shown_pose_revisions(revisions, latest: int | None) -> list[int]:
    """The pose revisions a revision slider can show: those of the graph revisions (or the latest alone)."""
    shown = sorted(set(effective_pose_revisions(list(revisions))) - {None})
    return shown or ([latest] if latest is not None else [])


def thin_pose_history(history: dict, shown: list[int], tolerance_m: float = 0.01) -> list[PoseSample]:
    """Each keyframe's position at every shown pose revision, kept only where it moved (>= tolerance).

    Cost follows the pose rows: a row counts from the first shown revision at or after it, unless a newer row
    of the same keyframe replaces it before that.
    """
    out = []
    for (agent, seq), rows in sorted(history.items()):
        last = None
        for i, (rev, T) in enumerate(rows):
            j = bisect.bisect_left(shown, rev)
            if j == len(shown):
                break
            if i + 1 < len(rows) and rows[i + 1][0] <= shown[j]:
                continue
            xy = T[:2, 3]
            if last is None or float(np.hypot(*(xy - last))) >= tolerance_m:
                out.append(PoseSample(agent, int(seq), int(shown[j]), float(xy[0]), float(xy[1])))
                last = xy
    return out


def scene_history(store) -> SceneHistory:
    revisions = tuple(store.graph_revisions())
    latest = store.latest_pose_revision()
    latest_rev = None if latest is None else latest.revision
    history = pose_history(store, latest_rev)
    poses = thin_pose_history(history, shown_pose_revisions(revisions, latest_rev))
    accepted = loop_revisions(store) if latest_rev is not None else {}
    loops = tuple((e.edge_id, e.target_agent, int(e.target_seq), e.source_agent, int(e.source_seq), e.kind,
                   accepted.get(e.edge_id, 0), bool(e.joined))
                  for e in (slam_tables.loop_edges(store) if latest_rev is not None else []))
    agents = sorted({a.agent_id for a in store.list_agents()} | {a for a, _ in history})
    return SceneHistory(revisions, latest_rev, tuple(all_node_versions(store)), tuple(all_edges(store)),
                        tuple(store.events()), tuple(poses), loops, tuple(agents))
