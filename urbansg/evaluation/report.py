"""A run's report: what the store holds, scored against the simulator's ground truth (no gRPC).

``read_inputs(store)`` collects plain data (estimated keyframe poses, maps, loop edges, scene-graph nodes,
events); ``compute_report(inputs, gt)`` scores it and returns a frozen ``RunReport`` (``.to_dict()`` is
report.json). Frames: the agents' world frames are unknown to the system, so the ground truth is brought
into the estimate's frame by one rigid Umeyama alignment per map (over that map's keyframe positions);
the static objects and junctions of every map are brought into the largest map's frame through their own map's
alignment (ground truth as the bridge). The alignment is
Umeyama in the ground plane (yaw and translation): both frames are gravity-aligned. With the maps joined
this is one alignment for everything, as urbansg/evaluation/slam_run.py does.

Dynamic tracks go the other way: each track's observations (world positions from the keyframes' latest poses) are
brought into the ground-truth frame through the inverse of their agent's map alignment, and their store stamps to
simulator time through the agent's keyframe stamps (store minus simulator stamp, median over its keyframes); then
``scenegraph.evaluate.dynamic_track_scores`` associates them with the simulator's moving actors and parked cars.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from urbansg.evaluation.groundtruth import GroundTruth
from scenegraph.boxes import GroundBox
from urbansg.core.records import LoopEdge
from urbansg.core.scene import Layer
from urbansg.core.scenegraph_config import EvalParams, TrackParams
from scenegraph.evaluate import (TRACK_FOLLOW_M, LabelledBox, TrackScores, TrackToScore, dynamic_track_scores,
                                 intersection_scores, static_object_scores)
from slam.metrics import kitti_relative_error
from urbansg.core.geometry import inverse, pose_error, umeyama_ground_plane, umeyama_rigid, yaw_from_quaternion

WRONG_LOOP_M, WRONG_LOOP_DEG = 1.0, 3.0  # a loop edge this far from the ground-truth relative pose is wrong


@dataclass(frozen=True)
class StaticNode:
    label: str  # canonical class
    box: GroundBox  # estimate frame
    agents: frozenset  # agents whose observations make up the node


@dataclass(frozen=True, eq=False)
class TrackNode:
    """A dynamic-layer node with its member observations."""
    parked: bool  # the node's 'parked' attribute
    agent: str  # the node's 'agent_id' attribute
    stamps: np.ndarray  # (N,) store stamps of the member observations (ascending)
    positions: np.ndarray  # (N, 3) estimate's world frame: the observation through its keyframe's latest pose
    node_id: int | None = None


@dataclass(frozen=True)
class ReportInputs:
    T_world_keyframe: dict  # (agent_id, seq) -> estimated 4x4 pose
    map_of: dict  # agent_id -> map id
    loop_edges: tuple[LoopEdge, ...]
    static_nodes: tuple[StaticNode, ...]
    intersections: np.ndarray  # (P, 2) estimate frame
    tracks: tuple[bool, ...]  # per dynamic track node: parked?
    events: dict  # kind -> count
    intersection_agents: tuple = ()  # per intersection: the agents whose turns it was found from (empty: unknown)
    dynamic_tracks: tuple = ()  # TrackNode per dynamic track node (with its observations); empty: not read
    keyframe_stamps: dict = field(default_factory=dict)  # (agent_id, seq) -> store stamp


@dataclass(frozen=True)
class AgentScores:
    keyframes: int
    ate_m: float
    rel_trans_pct: float
    rel_rot_deg_per_km: float


@dataclass(frozen=True)
class ObjectScores:
    count: int  # predicted objects scored
    reference: int
    precision: float
    recall: float
    miou: float


@dataclass(frozen=True)
class IntersectionScores:
    count: int
    reference: int
    precision: float
    recall: float
    f1: float
    missed_xy: tuple = ()  # reference junctions (estimate frame) with no prediction within the radius


@dataclass(frozen=True)
class RunReport:
    agents: dict  # agent_id -> AgentScores
    ate_m: float  # all agents jointly
    loops_intra: int
    loops_inter: int
    loops_wrong: int
    loops_wrong_inter: int
    maps: int
    static_any: ObjectScores
    static_all: ObjectScores
    intersections_all: IntersectionScores
    intersections_turned: IntersectionScores
    intersections_strict: IntersectionScores  # one to one within STRICT_JUNCTION_M, against every junction passed
    tracks: int
    parked: int
    events: dict
    alignment: str
    timing: dict = field(default_factory=dict)
    wrong_loops: tuple = ()  # (target (agent, seq), source (agent, seq), translation error m, rotation error deg)
    track_scores: TrackScores | None = None  # None: no actors in the ground truth or no track observations read
    tracks_unscored: int = 0  # tracks without observations or in a map with no alignment

    @property
    def maps_joined(self) -> bool:
        return self.maps == 1

    def to_dict(self) -> dict:
        r = lambda v: None if v is None or (isinstance(v, float) and math.isnan(v)) else round(float(v), 4)
        obj = lambda s: {"count": s.count, "reference": s.reference, "precision": r(s.precision),
                         "recall": r(s.recall), "miou": r(s.miou)}
        inter = lambda s: {"count": s.count, "reference": s.reference, "precision": r(s.precision),
                           "recall": r(s.recall), "f1": r(s.f1)}
        return {
            "agents": {a: {"keyframes": s.keyframes, "ate_m": r(s.ate_m), "rel_trans_pct": r(s.rel_trans_pct),
                           "rel_rot_deg_per_km": r(s.rel_rot_deg_per_km)} for a, s in sorted(self.agents.items())},
            "ate_m": r(self.ate_m),
            "loop_closures": {"intra": self.loops_intra, "inter": self.loops_inter, "wrong": self.loops_wrong,
                              "wrong_inter": self.loops_wrong_inter,
                              "wrong_means": f"> {WRONG_LOOP_M:g} m or {WRONG_LOOP_DEG:g} deg from the ground-truth relative pose",
                              "wrong_edges": [{"target": list(t), "source": list(src), "error_m": r(m), "error_deg": r(d)}
                                              for t, src, m, d in self.wrong_loops]},
            "maps_joined": self.maps_joined, "maps": self.maps,
            "static_objects": {**obj(self.static_any), "seen_by_all_agents": obj(self.static_all)},
            "intersections": {**inter(self.intersections_all), "turned": inter(self.intersections_turned),
                              "strict": inter(self.intersections_strict),
                              "missed_turned_xy": [list(map(r, p)) for p in self.intersections_turned.missed_xy]},
            "dynamic_tracks": {"count": self.tracks, "parked": self.parked, "moving": self.tracks - self.parked,
                               **_track_dict(self.track_scores, self.tracks_unscored, r)},
            "events": {k: int(self.events.get(k, 0)) for k in ("merge", "split", "retransform")}
            | {k: int(v) for k, v in sorted(self.events.items())},
            "alignment": self.alignment,
            "timing": {k: r(v) for k, v in self.timing.items()},
        }


TRACK_MEANS = (f"a track follows the real actor (moving actor or parked car) with the smallest median ground-plane "
               f"distance between its observations and the actor at the observation times, when under "
               f"{TRACK_FOLLOW_M:g} m (ground-truth frame); else it is false. tracks_per_actor: following tracks per "
               f"actor followed; per_agent: the same per (actor, agent); state: the track's parked/moving against the "
               f"actor's ground-truth motion extent over the track's time span, parked under "
               f"{TrackParams().parked_motion_m:g} m "
               f"(state_confusion: ground truth -> track)")


def _track_dict(s: TrackScores | None, unscored: int, r) -> dict:
    if s is None:
        return {"scored": 0, "unscored": unscored, "following": None, "false": None, "following_fraction": None,
                "actors_followed": None, "tracks_per_actor": None, "fragmented_actors": None,
                "per_agent": None, "state_accuracy": None, "state_confusion": None, "median_distance_m": None,
                "actors_followed_by_kind": None, "means": TRACK_MEANS}
    return {"scored": s.count, "unscored": unscored, "following": s.following, "false": s.count - s.following,
            "following_fraction": r(s.following_fraction), "actors_followed": s.actors_followed,
            "tracks_per_actor": r(s.tracks_per_actor), "fragmented_actors": s.fragmented_actors,
            "per_agent": {"pairs": s.actor_agent_pairs, "tracks_per_actor": r(s.tracks_per_actor_agent),
                          "fragmented": s.fragmented_pairs},
            "state_accuracy": r(s.state_accuracy), "state_confusion": s.state_confusion,
            "median_distance_m": r(s.median_distance_m), "actors_followed_by_kind": s.actors_followed_by_kind,
            "means": TRACK_MEANS}


# -- reading the store ---------------------------------------------------------------------------
def read_inputs(store) -> ReportInputs:
    from graph_store import report_reads, slam_tables
    from scenegraph.labels import canonical_label

    poses = slam_tables.latest_keyframe_poses(store)
    latest = store.latest_pose_revision()
    map_of = {a.agent_id: a.map_id for a in latest.agents} if latest else {}
    edges = tuple(slam_tables.loop_edges(store))
    agents_of = report_reads.agents_of_nodes(store)
    static = []
    for n in store.nodes_as_of(layer=Layer.STATIC):
        canonical = canonical_label(n.label)
        if canonical is None or n.box is None or not n.typed.confirmed:
            continue  # unconfirmed candidates (scenegraph.fusion: too little evidence) are not scored
        box = GroundBox(tuple(n.box.center), tuple(n.box.size), yaw_from_quaternion(n.box.quat_wxyz))
        static.append(StaticNode(canonical.cls, box, frozenset(agents_of.get(n.node_id, ()))))
    road = store.nodes_as_of(layer=Layer.ROAD)
    crossings = np.array([n.position[:2] for n in road if n.kind == "intersection"], float).reshape(-1, 2)
    crossing_agents = tuple(frozenset(n.typed.agents) for n in road if n.kind == "intersection")
    dynamic = store.nodes_as_of(layer=Layer.DYNAMIC)
    tracks = tuple(n.typed.parked for n in dynamic)
    kf_stamps = report_reads.keyframe_stamps(store)
    dynamic_tracks = _track_nodes(dynamic, report_reads.dynamic_members(store), poses, kf_stamps)
    events = report_reads.scene_event_counts(store)  # the map layer's keyframe nodes follow every pose change
    return ReportInputs(poses, map_of, edges, tuple(static), crossings, tracks, events, crossing_agents,
                        dynamic_tracks, kf_stamps)


def _track_nodes(nodes, members, poses: dict, kf_stamps: dict) -> tuple[TrackNode, ...]:
    """Each dynamic node with its member observations placed in the world through their keyframes' latest poses
    (an observation without a stamp takes its keyframe's; one whose keyframe has no pose is left out)."""
    by_node: dict[int, list] = {}
    for m in members:
        T = poses.get((m.agent_id, int(m.keyframe_seq)))
        if T is None:
            continue
        stamp = m.obs_stamp if m.obs_stamp is not None else kf_stamps.get((m.agent_id, int(m.keyframe_seq)))
        if stamp is None:
            continue
        world = T[:3, :3] @ np.array([m.x, m.y, m.z], float) + T[:3, 3]
        by_node.setdefault(int(m.node_id), []).append((float(stamp), *world))
    out = []
    for n in nodes:
        rows = np.array(sorted(by_node.get(n.node_id, ())), float).reshape(-1, 4)
        out.append(TrackNode(n.typed.parked, n.typed.agent_id, rows[:, 0],
                             rows[:, 1:], n.node_id))
    return tuple(out)


# -- scoring -------------------------------------------------------------------------------------
def align_per_map(est: dict, gt: dict, map_of: dict, full_3d: bool = False) -> dict:
    """map id -> T_est_gt (4x4) minimising the keyframe position error over that map's keyframes
    (``umeyama_ground_plane`` by default; ``full_3d``: ``umeyama_rigid``)."""
    fit = umeyama_rigid if full_3d else umeyama_ground_plane
    out = {}
    for m in sorted(set(map_of.values())):
        keys = [k for k in est if map_of.get(k[0]) == m and k in gt]
        if len(keys) >= 2:
            out[m] = fit(np.array([gt[k][:3, 3] for k in keys]), np.array([est[k][:3, 3] for k in keys]))
    return out


def loop_edge_error(edge: LoopEdge, gt: dict) -> tuple[float, float]:
    """(translation m, rotation deg) of an edge against the ground-truth relative pose."""
    t_err, r_err = pose_error(inverse(gt[edge.target]) @ gt[edge.source], edge.T_target_source)
    return t_err, float(np.degrees(r_err))


def move_box(T: np.ndarray, box: GroundBox) -> GroundBox:
    c = T[:3, :3] @ np.asarray(box.center, float) + T[:3, 3]
    return GroundBox(tuple(float(v) for v in c), box.size, box.yaw + math.atan2(T[1, 0], T[0, 0]))


def object_scores(nodes, seen, everything) -> ObjectScores:
    """Recall against the objects that were ``seen``; precision and mIoU against every ground-truth object
    (a prediction that matches a real object is right even when the 'seen' test missed that object)."""
    predicted = [LabelledBox(n.label, n.box) for n in nodes]
    recall = static_object_scores(predicted, [LabelledBox(o.cls, o.box) for o in seen])
    precision = static_object_scores(predicted, [LabelledBox(o.cls, o.box) for o in everything])
    return ObjectScores(len(predicted), len(seen), precision.precision, recall.recall, precision.diagnostics["mIoU"])


STRICT_JUNCTION_M = 15.0
STRICT_JUNCTIONS = EvalParams(intersection_match_m=STRICT_JUNCTION_M, intersections_one_to_one=True)


def junction_scores(predicted: np.ndarray, reference: np.ndarray, params: EvalParams = EvalParams()) -> IntersectionScores:
    """Paper protocol by default (nearest reference under 50 m); ``STRICT_JUNCTIONS``: one to one under 15 m."""
    s = intersection_scores(predicted, reference, params)
    missed = ()
    if len(reference):
        d = (np.full(len(reference), np.inf) if len(predicted) == 0 else
             np.linalg.norm(reference[:, None, :2] - np.asarray(predicted)[None, :, :2], axis=2).min(axis=1))
        missed = tuple(tuple(float(v) for v in p[:2]) for p in reference[d >= params.intersection_match_m])
    return IntersectionScores(s.n_predicted, s.n_reference, s.precision, s.recall, s.f1, missed)


def compute_report(inputs: ReportInputs, gt: GroundTruth, timing: dict | None = None,
                   turned: np.ndarray | None = None, passed: np.ndarray | None = None) -> RunReport:
    """``passed``/``turned``: indices into ``gt.junctions`` (default: computed from the GT trajectories)."""
    from urbansg.evaluation.groundtruth import turned_junctions

    est = {k: T for k, T in inputs.T_world_keyframe.items() if k in gt.T_world_keyframe}
    map_of = {a: inputs.map_of.get(a, f"unplaced-{a}") for a in {k[0] for k in est}}
    T_of_map = align_per_map(est, gt.T_world_keyframe, map_of)
    size = Counter(map_of[k[0]] for k in est)
    main = max(T_of_map, key=lambda m: (size[m], m)) if T_of_map else None
    T_main = T_of_map.get(main, np.eye(4))
    agents, all_err = {}, []
    for agent in sorted({k[0] for k in est}):
        keys = sorted(k for k in est if k[0] == agent)
        T = T_of_map.get(map_of[agent])
        if T is None:
            agents[agent] = AgentScores(len(keys), float("nan"), float("nan"), float("nan"))
            continue
        e = np.array([est[k][:3, 3] for k in keys])
        g = np.array([(T @ gt.T_world_keyframe[k])[:3, 3] for k in keys])
        err = np.sum((e - g) ** 2, axis=1)
        all_err += list(err)
        rel = kitti_relative_error([est[k] for k in keys], [gt.T_world_keyframe[k] for k in keys])
        agents[agent] = AgentScores(len(keys), float(np.sqrt(err.mean())), rel.translation_pct, rel.rotation_deg_per_km)
    edges = [e for e in inputs.loop_edges if e.target in gt.T_world_keyframe and e.source in gt.T_world_keyframe]
    errors = [(e, *loop_edge_error(e, gt.T_world_keyframe)) for e in edges]
    bad = [e for e, t, r in errors if t > WRONG_LOOP_M or r > WRONG_LOOP_DEG]
    wrong_loops = tuple((e.target, e.source, t, r) for e, t, r in errors if t > WRONG_LOOP_M or r > WRONG_LOOP_DEG)
    wrong, wrong_inter = len(bad), sum(1 for e in bad if e.target[0] != e.source[0])
    inter = sum(1 for e in edges if e.target[0] != e.source[0])
    # static objects and junctions: each prediction is moved into the main map's frame through the ground truth
    # (T_main @ inv(T of its own map)): with maps not joined, a map's objects sit in that map's frame
    T_fix = {m: T_main @ np.linalg.inv(T) for m, T in T_of_map.items()}
    fix = lambda agents_: T_fix.get(_map_of_members(agents_, map_of), np.eye(4))
    ref = {o.id: type(o)(o.id, o.cls, move_box(T_main, o.box)) for o in gt.objects}
    nodes = [StaticNode(n.label, move_box(fix(n.agents), n.box), n.agents) for n in inputs.static_nodes]
    n_agents = len(agents)
    everything = list(ref.values())
    static_any = object_scores(nodes, [ref[i] for i in sorted(gt.seen_any) if i in ref], everything)
    static_all = object_scores([n for n in nodes if len(n.agents) >= n_agents],
                               [ref[i] for i in sorted(gt.seen_all) if i in ref], everything)
    if passed is None or turned is None:
        passed, turned = turned_junctions(gt.junctions, gt.trajectories_xy)
    J = np.asarray(gt.junctions, float).reshape(-1, 2)
    J_est = (np.column_stack([J, np.zeros(len(J))]) @ T_main[:3, :3].T + T_main[:3, 3])[:, :2] if len(J) else J
    P = np.asarray(inputs.intersections, float).reshape(-1, 2)
    crossing_agents = tuple(inputs.intersection_agents) or (frozenset(),) * len(P)
    P = np.array([(fix(a) @ np.array([x, y, 0.0, 1.0]))[:2] for (x, y), a in zip(P, crossing_agents)]).reshape(-1, 2)
    track_scores, tracks_unscored = score_tracks(inputs, gt, T_of_map, map_of)
    return RunReport(
        agents, float(np.sqrt(np.mean(all_err))) if all_err else float("nan"), len(edges) - inter, inter, wrong, wrong_inter,
        len(set(map_of.values())), static_any, static_all,
        junction_scores(P, J_est[np.asarray(passed, int)]),
        junction_scores(P, J_est[np.asarray(turned, int)]),
        junction_scores(P, J_est[np.asarray(passed, int)], STRICT_JUNCTIONS),
        len(inputs.tracks), sum(inputs.tracks), dict(inputs.events),
        f"ground truth moved into the estimate's frame: rigid Umeyama alignment in the ground plane (yaw + translation) "
        f"per map over its keyframe positions "
        f"({len(T_of_map)} map(s)); objects and junctions of the other maps moved into the largest map's frame "
        f"through their map's alignment; dynamic tracks moved into the ground truth's frame through the inverse of "
        f"their agent's map alignment", dict(timing or {}), wrong_loops, track_scores, tracks_unscored)


def score_tracks(inputs: ReportInputs, gt: GroundTruth, T_of_map: dict, map_of: dict) -> tuple[TrackScores | None, int]:
    """(scores, tracks not scored). A track's observations go into the ground-truth frame through the inverse of its
    agent's map alignment; its store stamps to simulator time through the agent's stamp offset (median of store minus
    simulator stamp over the agent's keyframes; 0 when no keyframe stamps are known on both sides)."""
    if not inputs.dynamic_tracks or not gt.actors:
        return None, max(len(inputs.dynamic_tracks), len(inputs.tracks))
    offsets = _time_offsets(inputs.keyframe_stamps, gt.keyframe_stamps)
    scored, unscored = [], 0
    for t in inputs.dynamic_tracks:
        T = T_of_map.get(map_of.get(t.agent))
        if T is None or len(t.stamps) == 0:
            unscored += 1
            continue
        G = np.linalg.inv(T)
        xy = (np.asarray(t.positions, float) @ G[:3, :3].T + G[:3, 3])[:, :2]
        scored.append(TrackToScore(t.parked, t.agent, np.asarray(t.stamps, float) - offsets.get(t.agent, 0.0), xy))
    return dynamic_track_scores(scored, gt.actors), unscored


def _time_offsets(store_stamps: dict, sim_stamps: dict) -> dict:
    """agent -> median(store stamp - simulator stamp) over its keyframes known on both sides."""
    diffs: dict = {}
    for k, t in store_stamps.items():
        if k in sim_stamps:
            diffs.setdefault(k[0], []).append(float(t) - float(sim_stamps[k]))
    return {a: float(np.median(d)) for a, d in diffs.items()}


def _map_of_members(agents, map_of: dict):
    """The map a node's members lie in (the first agent's that has one; None: unknown, no correction)."""
    maps = [map_of[a] for a in sorted(agents) if a in map_of]
    return maps[0] if maps else None


# -- merge / split correctness -------------------------------------------------------------------
def majority_instance(instances) -> int | None:
    """The ground-truth instance most of a node's observations belong to (None: mostly false positives)."""
    counts = Counter(instances)
    if not counts:
        return None
    best = max(counts.values())
    return min((i for i, c in counts.items() if c == best), key=lambda i: (i is None, i if i is not None else 0))


def merge_is_right(groups) -> bool:
    """A merge of nodes (each a list of its observations' GT instances) is right when all belong to one object."""
    majority = {majority_instance(g) for g in groups}
    return len(majority) == 1 and None not in majority


def split_is_right(groups) -> bool:
    """A split into parts is right when the parts belong to pairwise different ground-truth objects."""
    majority = [majority_instance(g) for g in groups]
    return len(set(majority)) == len(majority)


def judge_events(store, instance_of_obs: dict) -> dict:
    """{'merge': (right, total), 'split': (right, total)} over the store's events; ``instance_of_obs``: obs_id ->
    GT instance (None for a false positive). Members are read just before (merged nodes) and at (split parts)
    the event's revision."""
    out = {"merge": [0, 0], "split": [0, 0]}
    for e in store.events():
        if e.kind not in out:
            continue
        if e.kind == "merge":
            groups = [[instance_of_obs.get(o) for o in store.node_members(n, e.revision - 1)] for n, _ in e.nodes]
            right = merge_is_right(groups)
        else:
            groups = [[instance_of_obs.get(o) for o in store.node_members(n, e.revision)] for n, _ in e.nodes]
            right = split_is_right([g for g in groups if g])
        out[e.kind][0] += right
        out[e.kind][1] += 1
    return {k: tuple(v) for k, v in out.items()}


def instances_from_points(points_of_obs: dict, keyframe_of_obs: dict, T_world_keyframe: dict, objects,
                          margin_m: float = 0.3, min_share: float = 0.5) -> dict:
    """GT instance of each static observation from geometry alone (where the agents' labels are not at hand,
    as in the demo): its points (keyframe frame) through the keyframe's ground-truth pose, and the GT object whose
    box (grown by ``margin_m``) holds the most of them, if that is at least ``min_share``; else None (a false
    positive). ``points_of_obs``: obs_id -> (N, 3); ``keyframe_of_obs``: obs_id -> (agent, seq); ``objects``:
    GtObject (``urbansg.evaluation.groundtruth.furniture``)."""
    from scipy.spatial import cKDTree

    objects = list(objects)
    if not objects:
        return {o: None for o in points_of_obs}
    centres = np.array([ob.box.center[:2] for ob in objects])
    reach = max(math.hypot(ob.box.size[0], ob.box.size[1]) / 2 for ob in objects) + margin_m
    tree = cKDTree(centres)
    out = {}
    for obs_id, pts in points_of_obs.items():
        T = T_world_keyframe.get(keyframe_of_obs.get(obs_id))
        if T is None or len(pts) == 0:
            out[obs_id] = None
            continue
        world = np.asarray(pts, float)[:, :3] @ T[:3, :3].T + T[:3, 3]
        best, best_n = None, 0
        for i in tree.query_ball_point(world[:, :2].mean(axis=0), reach + float(np.ptp(world[:, :2], axis=0).max())):
            b = objects[i].box
            c, s = math.cos(-b.yaw), math.sin(-b.yaw)
            d = world - np.asarray(b.center)
            local = np.column_stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]])
            n = int(np.all(np.abs(local) <= np.asarray(b.size) / 2 + margin_m, axis=1).sum())
            if n > best_n or (n == best_n and best is not None and objects[i].id < best):
                best, best_n = objects[i].id, n
        out[obs_id] = best if best_n >= min_share * len(world) else None
    return out
