"""The SLAM worker's core, without I/O: keyframes in arrival order -> one pose graph over all agents.

Deterministic: the same keyframes (and, on replay, the same accepted loop edges) in the same order
give the same graph, which is what makes restarts safe (see slam/worker.py).
"""
from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from urbansg.lidar.registration import PreparedScan
from slam import scancontext as sc
from slam.candidates import ScanContextIndex, proximity_candidates
from urbansg.core.slam_config import SlamConfig
from slam.maps import MapRegistry
from slam.posegraph import PoseGraph
from slam.verification import prepare_for_matching, verify_loop
from urbansg.core.geometry import matrix_from_tq, pose_error, pose_from_xy_yaw
from urbansg.core.records import LoopEdge


@dataclass
class _Agent:
    index: int
    keys: list[int] = field(default_factory=list)
    T_odom_last: np.ndarray | None = None
    travel: float = 0.0
    last_loop_travel: float = -np.inf


@dataclass
class Timings:
    scancontext: float = 0.0
    verification: float = 0.0
    optimisation: float = 0.0

    def as_ms(self) -> dict[str, float]:
        return {k: round(v * 1e3, 3) for k, v in vars(self).items()}


ScanLoader = Callable[[str, int], PreparedScan]


class SlamEngine:
    def __init__(self, config: SlamConfig = SlamConfig(), scan_loader: ScanLoader | None = None):
        self.config = config
        self.params = sc.ScanContextParams(config.sc_rings, config.sc_sectors, config.sc_max_radius,
                                           config.sc_height_offset)
        self.graph = PoseGraph(config)
        self.maps = MapRegistry()
        self.index = ScanContextIndex(self.params, config.ring_key_search)
        self.nodes: list[tuple[str, int]] = []  # key -> (agent, seq)
        self.key_of: dict[tuple[str, int], int] = {}
        self.T_odom: list[np.ndarray] = []  # key -> T_odom_keyframe
        self._travel = _Column((), np.float64)  # key -> agent's travelled distance (m)
        self.agents: dict[str, _Agent] = {}
        self._node_agent = _Column((), np.int64)
        self._pos = _Column((3,), np.float64)
        self._scans: OrderedDict[int, PreparedScan] = OrderedDict()
        self._scan_loader = scan_loader
        self.timings = Timings()
        self.loop_edges: list[LoopEdge] = []
        self.verifications = 0  # GICP verifications attempted (accepted ones are in loop_edges)
        self.since_batch = 0
        # matches between maps are confirmed along the sequence, which allows the looser fitness of head-on views
        self._join_config = config.model_copy(update={"verify_max_fitness": config.verify_max_fitness_join}) \
            if config.join_confirmations > 0 else config
        # joins verified but not yet confirmed: the keyframes that confirm them may still be on their way
        self._pending_joins: list[_PendingJoin] = []
        self._ambiguous: set[int] = set()  # keyframes whose matches supported two contradicting joins

    # -- public ----------------------------------------------------------------------------
    def add_keyframe(self, agent_id: str, seq: int, arrival: int, T_odom_keyframe: np.ndarray, desc: np.ndarray,
                     scan: PreparedScan | Callable[[], PreparedScan] | None = None,
                     replay_edges: list[LoopEdge] | None = None) -> list[LoopEdge]:
        """Add one keyframe; detect and verify loops (or, on replay, apply the given ones).

        ``scan`` may be a callable: preparing a scan costs more than the rest of a keyframe, and only
        keyframes that take part in a verification need it."""
        key = len(self.nodes)
        t0 = time.perf_counter()
        self._add_node(agent_id, seq, key, np.asarray(T_odom_keyframe, dtype=np.float64))
        self.graph.update()
        self._set_position(key, self.graph.pose(key))
        self.timings.optimisation += time.perf_counter() - t0
        if scan is not None and not callable(scan):
            self._cache_scan(key, scan)
        if replay_edges is None:
            edges = self._detect(agent_id, key, arrival, desc, scan)
        else:
            edges = list(replay_edges)
            self.index.add(key, desc)
        applied = [self._apply_edge(e) for e in edges]
        self._maybe_batch()
        return applied

    def world_odom(self) -> dict[str, tuple[str, np.ndarray]]:
        """Per agent: (map_id, T_world_odom) from its newest keyframe's estimate."""
        out = {}
        for agent_id, a in self.agents.items():
            key = a.keys[-1]
            T_world_odom = self.graph.pose(key) @ np.linalg.inv(self.T_odom[key])
            out[agent_id] = (self.maps.map_of(agent_id), T_world_odom)
        return out

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        return self.graph.poses()

    # -- graph building ----------------------------------------------------------------------
    def _add_node(self, agent_id: str, seq: int, key: int, T_odom: np.ndarray) -> None:
        agent = self.agents.get(agent_id)
        if agent is None:
            agent = self.agents[agent_id] = _Agent(len(self.agents))
            first_agent = not self.nodes
            self.maps.new_agent(agent_id, key)
            T_world = self._anchor_pose() if first_agent else np.eye(4)  # a new map's frame is its first keyframe
            self.graph.add_pose(key, T_world)
            self.graph.add_prior(key, T_world)
        else:
            last = agent.keys[-1]
            T_rel = np.linalg.inv(agent.T_odom_last) @ T_odom
            agent.travel += float(np.linalg.norm(T_rel[:3, 3]))
            self.graph.add_pose(key, self.graph.pose(last) @ T_rel)
            self.graph.add_between("odometry", last, key, T_rel)
        agent.keys.append(key)
        agent.T_odom_last = T_odom
        self.nodes.append((agent_id, seq))
        self.key_of[(agent_id, seq)] = key
        self.T_odom.append(T_odom)
        self._travel.append(agent.travel)
        self._node_agent.append(agent.index)
        self._pos.append(np.zeros(3))

    def _anchor_pose(self) -> np.ndarray:
        a = self.config.anchor_pose
        return np.eye(4) if a is None else matrix_from_tq(a[:3], a[3:7])

    @property
    def travel(self) -> np.ndarray:
        return self._travel.view

    @property
    def _positions(self) -> np.ndarray:
        return self._pos.view

    def _set_position(self, key: int, T: np.ndarray) -> None:
        self._positions[key] = T[:3, 3]

    def _refresh_positions(self) -> None:
        keys, T = self.graph.poses()
        self._positions[keys] = T[:, :3, 3]

    def _apply_edge(self, edge: LoopEdge) -> LoopEdge:
        t0 = time.perf_counter()
        target = self.key_of[(edge.target_agent, edge.target_seq)]
        source = self.key_of[(edge.source_agent, edge.source_seq)]
        map_t, map_s = self.maps.map_of(edge.target_agent), self.maps.map_of(edge.source_agent)
        self.graph.add_between("loop", target, source, edge.T_target_source)
        joined = map_t != map_s
        if joined:
            self._join(target, source, edge.T_target_source, map_t, map_s)
        else:
            self.graph.update(self.config.isam_extra_updates)
        self._refresh_positions()
        self.loop_edges.append(edge)
        src = self.agents[edge.source_agent]
        src.last_loop_travel = src.travel
        self.timings.optimisation += time.perf_counter() - t0
        return edge if edge.joined == joined else _with_joined(edge, joined)

    def _join(self, target: int, source: int, T_t_s: np.ndarray, map_t: str, map_s: str) -> None:
        survivor, absorbed = self.maps.join(map_t, map_s)
        T_target, T_source = self.graph.pose(target), self.graph.pose(source)
        if absorbed.map_id == map_s:  # absorbed frame -> survivor frame
            D = T_target @ T_t_s @ np.linalg.inv(T_source)
        else:
            D = T_source @ np.linalg.inv(T_t_s) @ np.linalg.inv(T_target)
        moved_agents = {self.agents[a].index for a in absorbed.agents}
        keys, T = self.graph.poses()
        mask = np.isin(self._node_agent.view[keys], list(moved_agents))
        initial = {int(k): D @ T[i] for i, k in zip(np.flatnonzero(mask), keys[mask])}
        self.graph.drop_prior(absorbed.anchor_key)
        self.graph.rebuild(initial)
        self.since_batch = 0

    def _maybe_batch(self) -> None:
        self.since_batch += 1
        if self.config.batch_every and self.since_batch >= self.config.batch_every:
            t0 = time.perf_counter()
            self.graph.rebuild()
            self._refresh_positions()
            self.since_batch = 0
            self.timings.optimisation += time.perf_counter() - t0

    # -- loop detection ----------------------------------------------------------------------
    def _detect(self, agent_id: str, key: int, arrival: int, desc: np.ndarray,
                scan: PreparedScan | None) -> list[LoopEdge]:
        cfg = self.config
        agent = self.agents[agent_id]
        t0 = time.perf_counter()
        excluded = set(agent.keys[-(cfg.sc_exclude_recent + 1):])
        found = self.index.query(desc, cfg.sc_candidates, excluded)
        self.index.add(key, desc)
        self.timings.scancontext += time.perf_counter() - t0
        confirmed = self._retry_pending_joins(agent_id, key, arrival)
        if confirmed:
            return confirmed
        if agent.travel - agent.last_loop_travel < cfg.loop_min_spacing:
            return []
        for cand in found:
            if cand.distance > cfg.sc_threshold:
                break
            if self._plausible(key, cand.key):
                yaw = sc.yaw_of_shift(cand.shift, self.params)
                joining = self.maps.map_of(self.nodes[cand.key][0]) != self.maps.map_of(agent_id)
                if joining and {cand.key, key} & self._ambiguous:
                    break
                # A street looks alike from both ends: a view driven the other way often has its best
                # column shift half a turn off, so the half turn is the second hypothesis.
                for turn in (0.0, np.pi) if cfg.verify_half_turn else (0.0,):
                    edge = self._verify(arrival, cand.key, key, pose_from_xy_yaw(0.0, 0.0, yaw + turn), "scancontext",
                                        cand.distance, scan, self._join_config if joining else cfg)
                    if edge is None:
                        continue
                    if not joining:
                        if self._turned_from_estimate(cand.key, key, edge):
                            continue
                        return [edge]
                    pending = _PendingJoin(edge, cand.key, key)
                    confirmations, refused = self._confirm_join(arrival, pending, upto=key + 1,
                                                                query_keys=self._spaced(agent_id, key, True),
                                                                target_keys=self._spaced(self.nodes[cand.key][0], cand.key,
                                                                                         False))
                    if not refused and len(confirmations) >= self._join_config.join_confirmations:
                        if not self._contradicted(pending):
                            return [edge, *confirmations]
                        refused = True
                    if not refused:  # confirmations found so far count; the rest may still be on their way
                        pending.confirmations = tuple(confirmations)
                        self._pending_joins = [*self._pending_joins[-(MAX_PENDING_JOINS - 1):], pending]
                break  # one candidate per keyframe and kind bounds the worker's cost
        return self._proximity(agent_id, key, arrival, scan)

    def _turned_from_estimate(self, target: int, source: int, edge: LoopEdge) -> bool:
        """A loop within one map whose rotation is far from the map's own estimate: the wrong half turn of a
        street that looks alike from both ends (heading drift within a map is a few degrees per km)."""
        T_estimate = np.linalg.inv(self.graph.pose(target)) @ self.graph.pose(source)
        return np.degrees(pose_error(T_estimate, edge.T_target_source)[1]) > self.config.same_map_max_rotation

    def _plausible(self, key: int, cand: int) -> bool:
        """Own-trajectory candidates need travel between them; same-map ones must be near the estimate."""
        (agent, _), (cand_agent, _) = self.nodes[key], self.nodes[cand]
        if agent == cand_agent and self.travel[key] - self.travel[cand] < self.config.sc_min_travel_same_agent:
            return False
        if self.maps.map_of(agent) == self.maps.map_of(cand_agent):
            return bool(np.linalg.norm(self._positions[key] - self._positions[cand]) <= self.config.sc_same_map_max_dist)
        return True

    def _proximity(self, agent_id: str, key: int, arrival: int, scan: PreparedScan | None) -> list[LoopEdge]:
        cfg = self.config
        members = [self.agents[a].index for a in self.maps.agents_in(self.maps.map_of(agent_id))]
        agent_idx = self.agents[agent_id].index
        keys = np.arange(key)
        eligible = np.isin(self._node_agent.view[:key], members)
        own = self._node_agent.view[:key] == agent_idx
        eligible &= ~own | (self.travel[key] - self.travel[:key] >= cfg.prox_min_travel)
        near = proximity_candidates(self._positions[key], self._positions[:key][eligible], keys[eligible],
                                    cfg.prox_radius)
        if not near:
            return []
        cand = near[0]
        T_init = np.linalg.inv(self.graph.pose(cand)) @ self.graph.pose(key)
        edge = self._verify(arrival, cand, key, T_init, "proximity", float("nan"), scan)
        return [] if edge is None else [edge]

    def _verify(self, arrival: int, target: int, source: int, T_init: np.ndarray, kind: str, sc_distance: float,
                scan: PreparedScan | None, config: SlamConfig | None = None) -> LoopEdge | None:
        t0 = time.perf_counter()
        self.verifications += 1
        try:
            target_scan = self._scan(target)
            if callable(scan) and source not in self._scans:
                self._cache_scan(source, scan())
            source_scan = self._scan(source)
            verdict = verify_loop(target_scan, source_scan, T_init, config or self.config)
        finally:
            self.timings.verification += time.perf_counter() - t0
        if not verdict.accepted:
            return None
        (ta, ts), (sa, ss) = self.nodes[target], self.nodes[source]
        return LoopEdge(arrival, ta, ts, sa, ss, verdict.T_target_source, kind, sc_distance, verdict.fitness,
                        verdict.inlier_ratio)

    def _retry_pending_joins(self, agent_id: str, key: int, arrival: int) -> list[LoopEdge]:
        """A join that waited for confirmation is tried again when a keyframe of either of its two agents arrives
        that lies ahead of its pair along that agent's sequence (within ``join_pending_m`` of travel): the
        counterparts of a head-on meeting may reach the worker after the join was found, from either agent, so
        the pairs tried do not depend on which agent's keyframes arrived first. A pair is tried once.
        Applied edges carry this arrival, so a restart replays them where they were applied."""
        cfg = self._join_config
        for pending in list(self._pending_joins):
            target_agent, source_agent = self.nodes[pending.target][0], self.nodes[pending.source][0]
            behind_both = all(self.agents[a].travel - self.travel[k] > cfg.join_pending_m
                              for a, k in ((target_agent, pending.target), (source_agent, pending.source)))
            if self.maps.map_of(target_agent) == self.maps.map_of(source_agent) or behind_both:
                self._pending_joins.remove(pending)
                continue
            if agent_id not in (target_agent, source_agent):
                continue
            is_source = agent_id == source_agent
            ahead = self.travel[key] - self.travel[pending.source if is_source else pending.target]
            if not cfg.join_confirm_spacing <= ahead <= cfg.join_pending_m:
                continue
            edges, refused = self._confirm_join(arrival, pending, upto=key + 1,
                                                query_keys=[key] if is_source else [],
                                                target_keys=[] if is_source else [key])
            if refused:
                self._pending_joins.remove(pending)
                continue
            pending.confirmations = (*pending.confirmations, *edges)
            if len(pending.confirmations) >= cfg.join_confirmations:
                self._pending_joins.remove(pending)
                if self._contradicted(pending):
                    continue
                return [replace(e, query_arrival=arrival) for e in (pending.edge, *pending.confirmations)]
        return []

    def _confirm_join(self, arrival: int, pending: "_PendingJoin", upto: int, query_keys: list[int],
                      target_keys: list[int]) -> tuple[list[LoopEdge], bool]:
        """Sequence consistency of a loop that would join two maps: ``join_confirmations`` more keyframe pairs
        (``join_confirm_spacing`` apart along each agent) must also verify across the two maps at the transform
        this loop implies. Each of ``query_keys`` (the query agent's keyframes) is paired with the target map's
        keyframes nearest its predicted pose (``join_confirm_neighbours``: head-on views overlap little, and the
        nearest keyframe is not always the one that registers), each of ``target_keys`` (the target agent's) with
        the query map's nearest, among the first ``upto`` nodes. Where the agents part at a junction (one turned, the other drove
        on) only one side has a counterpart. Returns (the confirming loop edges found, refused): the edges are
        applied after the joining one once there are enough (kind "proximity"); pairs the join tried before are
        not tried again and the confirmations found before count; refused: a pair verified somewhere else than
        the join predicts, evidence against it. A wrong place that happens to align (a repetitive street, a view
        matched the wrong way round) does not line up along the sequence; loops within a map are checked by the
        optimiser's robust kernel and the rotation check instead. Reads only the graph, the scans and the waiting
        joins' bookkeeping, so the same arrival order rebuilds the same graph."""
        cfg = self._join_config
        target, source = pending.target, pending.source
        map_t, map_s = self.maps.map_of(self.nodes[target][0]), self.maps.map_of(self.nodes[source][0])
        if cfg.join_confirmations <= 0 or map_t == map_s:
            return [], False
        D = self._join_transform(pending)
        D_inv = np.linalg.inv(D)
        pairs = [(n, k) for k in query_keys for n in self._nearest_in(map_t, D @ self.graph.pose(k), upto)]
        pairs += [(n, k) for n in target_keys for k in self._nearest_in(map_s, D_inv @ self.graph.pose(n), upto)]
        pairs = [p for p in dict.fromkeys(pairs) if p not in pending.tried]
        t0 = time.perf_counter()
        try:
            return self._confirm_pairs(arrival, pending, pairs, D)
        finally:
            self.timings.verification += time.perf_counter() - t0

    def _join_transform(self, pending: "_PendingJoin") -> np.ndarray:
        """The transform a waiting join implies: source map -> target map, at the current estimates."""
        return self.graph.pose(pending.target) @ pending.edge.T_target_source @ np.linalg.inv(self.graph.pose(pending.source))

    def _contradicted(self, pending: "_PendingJoin") -> bool:
        """Whether another join waiting between the same two maps was verified somewhere else than this one
        predicts. A street can look alike turned by half a turn about the point midway between two agents
        meeting head-on: that wrong alignment lines up along both sequences as well as the true one does,
        and both are verified near each other; a join is applied only where no other evidence disagrees
        (the agents drive on, out of the symmetric stretch, and a later join has no rival). A conflict drops every
        join waiting between the two maps, and their keyframes no longer join maps."""
        cfg = self._join_config
        target, source = pending.target, pending.source
        map_t, map_s = self.maps.map_of(self.nodes[target][0]), self.maps.map_of(self.nodes[source][0])
        D = self._join_transform(pending)
        rivals = []
        for other in self._pending_joins:
            if other is pending:
                continue
            other_t = self.maps.map_of(self.nodes[other.target][0])
            other_s = self.maps.map_of(self.nodes[other.source][0])
            if {other_t, other_s} != {map_t, map_s}:
                continue
            D_other = D if other_t == map_t else np.linalg.inv(D)
            predicted = np.linalg.inv(self.graph.pose(other.target)) @ D_other @ self.graph.pose(other.source)
            t_err, r_err = pose_error(predicted, other.edge.T_target_source)
            if t_err > cfg.join_confirm_t or np.degrees(r_err) > cfg.join_confirm_r:
                rivals.append(other)
        if rivals:  # no join between these maps may later use the views that supported either side: ambiguous
            between = [p for p in self._pending_joins if p is pending or
                       {self.maps.map_of(self.nodes[k][0]) for k in (p.target, p.source)} == {map_t, map_s}]
            for join in (pending, *between):
                self._ambiguous.update((join.target, join.source))
                self._ambiguous.update(self.key_of[k] for e in join.confirmations for k in (e.target, e.source))
            self._pending_joins = [p for p in self._pending_joins if p not in between]
        return bool(rivals)

    def _spaced(self, agent_id: str, key: int, backwards_only: bool) -> list[int]:
        """Up to ``n`` keyframes of one agent nearest ``key`` in travel, each ``join_confirm_spacing`` from ``key``
        and from one another: only earlier ones, or on either side (``n``: twice the confirmations needed)."""
        cfg = self._join_config
        n = 2 * cfg.join_confirmations
        keys = [k for k in self.agents[agent_id].keys if k != key and (k < key or not backwards_only)]
        keys.sort(key=lambda k: abs(self.travel[k] - self.travel[key]))
        chosen: list[int] = []
        for k in keys:
            if all(abs(self.travel[k] - self.travel[c]) >= cfg.join_confirm_spacing for c in (key, *chosen)):
                chosen.append(k)
                if len(chosen) == n:
                    break
        return chosen

    def _nearest_in(self, map_id: str, predicted: np.ndarray, before: int) -> list[int]:
        """The keyframes of ``map_id`` (among the first ``before`` nodes) nearest a predicted pose, nearest first:
        ``join_confirm_neighbours`` of them, those within ``join_confirm_max_dist``."""
        n = self._join_config.join_confirm_neighbours
        members = [self.agents[a].index for a in self.maps.agents_in(map_id)]
        candidates = np.flatnonzero(np.isin(self._node_agent.view[:before], members))
        dist = np.linalg.norm(self._positions[candidates] - predicted[:3, 3][None], axis=1)
        order = np.argsort(dist, kind="stable")[:n]
        return [int(candidates[i]) for i in order if dist[i] <= self._join_config.join_confirm_max_dist]

    def _confirm_pairs(self, arrival: int, pending: "_PendingJoin", pairs: list, D: np.ndarray) -> tuple[list[LoopEdge], bool]:
        """Verify (target-map node, source-map node) pairs from the transform D implies until the join has its
        confirmations: (the agreeing edges, refused). A pair that verifies somewhere else refuses the join
        (evidence against it); one that does not verify at all (occlusion, a view the other way round) only fails
        to confirm. A confirmation is another pair of views: each of its keyframes ``join_confirm_spacing`` of
        travel from its agent's keyframes already in the join (a symmetric street aligned the wrong way round
        matches a view and its neighbours again and again, but does not line up along the sequence)."""
        cfg = self._join_config
        used = [pending.target, pending.source,
                *(self.key_of[k] for e in pending.confirmations for k in (e.target, e.source))]
        edges: list[LoopEdge] = []
        for t, s in pairs:
            if len(pending.confirmations) + len(edges) == cfg.join_confirmations:
                break
            if not self._independent((t, s), used) or {t, s} & self._ambiguous:
                continue
            pending.tried.add((t, s))
            T_init = np.linalg.inv(self.graph.pose(t)) @ D @ self.graph.pose(s)
            self.verifications += 1
            verdict = verify_loop(self._scan(t), self._scan(s), T_init, cfg)
            if not verdict.accepted:
                continue
            t_err, r_err = pose_error(T_init, verdict.T_target_source)
            if t_err > cfg.join_confirm_t or np.degrees(r_err) > cfg.join_confirm_r:
                return [], True
            (ta, ts), (sa, ss) = self.nodes[t], self.nodes[s]
            edges.append(LoopEdge(arrival, ta, ts, sa, ss, verdict.T_target_source, "proximity", float("nan"),
                                  verdict.fitness, verdict.inlier_ratio))
            used += [t, s]
        return edges, False

    def _independent(self, pair: tuple[int, int], used: list[int]) -> bool:
        spacing = self._join_config.join_confirm_spacing
        return all(self.nodes[k][0] != self.nodes[u][0] or abs(self.travel[k] - self.travel[u]) >= spacing
                   for k in pair for u in used)

    # -- scans -------------------------------------------------------------------------------
    def _cache_scan(self, key: int, scan: PreparedScan) -> None:
        self._scans[key] = scan
        self._scans.move_to_end(key)
        while len(self._scans) > self.config.scan_cache_size:
            self._scans.popitem(last=False)

    def _scan(self, key: int) -> PreparedScan:
        if key in self._scans:
            self._scans.move_to_end(key)
            return self._scans[key]
        if self._scan_loader is None:
            raise KeyError(f"scan of node {key} is not cached and no loader was given")
        scan = self._scan_loader(*self.nodes[key])
        self._cache_scan(key, scan)
        return scan

    def prepare(self, points: np.ndarray, labels: np.ndarray | None) -> PreparedScan:
        return prepare_for_matching(points, labels, self.config)

    def describe(self, points: np.ndarray, labels: np.ndarray | None) -> np.ndarray:
        from slam.verification import static_points

        kept = static_points(points, labels) if self.config.drop_dynamic else points
        return sc.descriptor(kept, self.params)


class _Column:
    """An append-only numpy column with amortised O(1) appends (views stay cheap at 50k rows)."""

    def __init__(self, shape: tuple[int, ...], dtype):
        self._data = np.zeros((1024, *shape), dtype=dtype)
        self._n = 0

    def append(self, value) -> None:
        if self._n == len(self._data):
            self._data = np.concatenate([self._data, np.zeros_like(self._data)])
        self._data[self._n] = value
        self._n += 1

    @property
    def view(self) -> np.ndarray:
        return self._data[: self._n]


MAX_PENDING_JOINS = 4  # each retry costs verifications; the newest candidates are kept


@dataclass(eq=False)  # identity: two waiting joins are never the same one
class _PendingJoin:
    edge: LoopEdge  # verified, waiting for its confirmations
    target: int
    source: int
    confirmations: tuple = ()  # confirming edges found so far (they count)
    tried: set = field(default_factory=set)  # (target-map node, source-map node) pairs verified for this join


def _with_joined(edge: LoopEdge, joined: bool) -> LoopEdge:
    return replace(edge, joined=joined)
