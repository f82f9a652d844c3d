"""The SLAM worker process: consume keyframes from the store in arrival order, publish pose revisions.

Restart safety: each batch's pose revision, its consumed keyframes (with their Scan Context
descriptors) and its accepted loop edges commit in ONE transaction (graph_store.slam_tables).
On start the worker replays the consumed keyframes and the stored loop edges through the same
deterministic engine - no loop detection, no scans read - and so rebuilds exactly the graph it had
published; then it continues after the last consumed arrival. Nothing is skipped or applied twice.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict
from dataclasses import replace

import numpy as np

from graph_store import slam_tables
from graph_store.notify import Waiter
from urbansg.core.records import AgentTransformRecord, KeyframePoseRecord, KeyframeRecord
from graph_store.worker_lock import lead
from urbansg.core.errors import StaleLeaseError
from urbansg.core.slam_config import SlamConfig
from slam.engine import SlamEngine
from urbansg.core.records import LoopEdge

log = logging.getLogger("urbansg.slam")


class SlamWorker:
    def __init__(self, store, config: SlamConfig = SlamConfig()):
        self.store = store
        self.config = config
        self.engine = SlamEngine(config, scan_loader=self._load_scan)
        self.last_arrival = 0
        self.next_edge_id = 0
        self._published = np.zeros((0, 4, 4))
        self.revisions = 0
        self.lease = None  # set while this worker leads the role (run); its revisions are fenced by it

    # -- restart -------------------------------------------------------------------------------
    def restore(self) -> int:
        """Rebuild the graph from the store; returns the number of keyframes replayed."""
        self.engine = SlamEngine(self.config, scan_loader=self._load_scan)
        consumed = slam_tables.consumed_keyframes(self.store)
        edges = defaultdict(list)
        stored_edges = slam_tables.loop_edges(self.store)
        for e in stored_edges:
            edges[e.query_arrival].append(e)
        odom = self._odometry(consumed[-1].arrival if consumed else 0)
        shape = (self.config.sc_rings, self.config.sc_sectors)
        for row in consumed:
            if row.node_key != len(self.engine.nodes):
                raise RuntimeError(f"slam_keyframes is inconsistent at arrival {row.arrival}: node {row.node_key}")
            desc = np.frombuffer(row.descriptor, dtype="<f4").reshape(shape)
            self.engine.add_keyframe(row.agent_id, row.seq, row.arrival, odom[row.arrival], desc,
                                     replay_edges=edges.get(row.arrival, []))
        self.last_arrival = consumed[-1].arrival if consumed else 0
        self.next_edge_id = len(stored_edges)
        published = slam_tables.latest_keyframe_poses(self.store)
        self._published = np.array([published.get(n, np.full((4, 4), np.nan)) for n in self.engine.nodes]).reshape(-1, 4, 4)
        return len(consumed)

    def _odometry(self, until: int) -> dict[int, np.ndarray]:
        out, after = {}, 0
        while after < until:
            batch = self.store.keyframes_after(after, limit=5000, with_scans=False)
            if not batch:
                break
            for k in batch:
                if k.arrival <= until:
                    out[k.arrival] = k.T_odom_keyframe
            after = batch[-1].arrival
        return out

    def _load_scan(self, agent_id: str, seq: int):
        k = self.store.get_keyframe(agent_id, seq)
        return self.engine.prepare(k.points(), _labels(k))

    # -- live ----------------------------------------------------------------------------------
    def step(self) -> int:
        """Consume one batch of new keyframes and publish one revision; returns how many were consumed."""
        batch = self.store.keyframes_after(self.last_arrival, limit=self.config.batch_keyframes)
        if not batch:
            return 0
        t0 = time.perf_counter()
        before = self.engine.timings.as_ms()
        consumed, new_edges = [], []
        for k in batch:
            points, labels = k.points(), _labels(k)
            desc = self.engine.describe(points, labels)
            key = len(self.engine.nodes)
            edges = self.engine.add_keyframe(k.agent_id, k.seq, k.arrival, k.T_odom_keyframe, desc,
                                             lambda p=points, lab=labels: self.engine.prepare(p, lab))
            consumed.append(slam_tables.SlamKeyframeRow(k.arrival, key, k.agent_id, k.seq,
                                                        np.ascontiguousarray(desc, dtype="<f4").tobytes()))
            new_edges.extend(edges)
        self._publish(batch, consumed, new_edges, before, time.perf_counter() - t0)
        self.last_arrival = batch[-1].arrival
        return len(batch)

    def _publish(self, batch: list[KeyframeRecord], consumed, edges: list[LoopEdge], before: dict, elapsed: float):
        keys, T = self.engine.poses()
        changed = self._changed(keys, T)
        kf_records = [KeyframePoseRecord(*self.engine.nodes[k], T[i]) for i, k in zip(changed, keys[changed])]
        agents = [AgentTransformRecord(a, m, T_wo) for a, (m, T_wo) in sorted(self.engine.world_odom().items())]
        rows = [replace(e, edge_id=self.next_edge_id + i) for i, e in enumerate(edges)]
        after = self.engine.timings.as_ms()
        cause = "map_join" if any(e.joined for e in edges) else "loop_closure" if edges else "keyframes"
        diagnostics = {
            "consumed_arrival": batch[-1].arrival, "keyframes": len(batch), "changed_poses": len(kf_records),
            "loop_edges": [f"{e.kind}:{e.target_agent}/{e.target_seq}<-{e.source_agent}/{e.source_seq}"
                           for e in edges],
            "maps": self.engine.maps.snapshot(), "batch_ms": round(elapsed * 1e3, 2),
            "epoch": None if self.lease is None else self.lease.epoch,  # which leadership wrote it
            "timings_ms": {k: round(after[k] - before[k], 2) for k in after},
        }
        revision = slam_tables.commit_slam_batch(self.store, cause, agents, kf_records, diagnostics, consumed, rows,
                                                 self.lease)
        self.next_edge_id += len(rows)
        self.revisions += 1
        log.info("published revision %d: consumed arrival %d (%d loop edges)", revision, batch[-1].arrival, len(rows))
        grown = np.full((len(self.engine.nodes), 4, 4), np.nan)
        grown[: len(self._published)] = self._published
        grown[keys[changed]] = T[changed]
        self._published = grown

    def _changed(self, keys: np.ndarray, T: np.ndarray) -> np.ndarray:
        """Indices (into keys) of poses to publish: new ones, and those that moved past the thresholds."""
        old = np.full((len(keys), 4, 4), np.nan)
        known = keys < len(self._published)
        old[known] = self._published[keys[known]]
        dt = np.linalg.norm(T[:, :3, 3] - old[:, :3, 3], axis=1)
        dr = np.linalg.norm(T[:, :3, :3] - old[:, :3, :3], axis=(1, 2)) / np.sqrt(2)  # ~ rotation angle
        moved = ~np.isfinite(dt) | (dt > self.config.publish_min_t) | (dr > self.config.publish_min_r)
        return np.flatnonzero(moved)

    def run(self, stop_event: threading.Event, wait: bool = False) -> None:
        """Run until ``stop_event`` is set, leading the store's SLAM role (``wait``: as a standby until it is
        free). A leader that lost its lease stops writing; with ``wait`` it goes back to standing by."""
        lead(self.store, "slam", lambda lease: self._lead(lease, stop_event), wait=wait, stop=stop_event)

    def _lead(self, lease, stop_event: threading.Event) -> None:
        self.lease = lease
        try:
            self._loop(stop_event)
        finally:
            self.lease = None

    def _loop(self, stop_event: threading.Event) -> None:
        replayed = self.restore()
        log.info("slam worker: replayed %d keyframes, continuing after arrival %d", replayed, self.last_arrival)
        waiter = Waiter(self.store, "ingest")
        try:
            self._steps(stop_event, waiter)
        finally:
            waiter.close()

    def _steps(self, stop_event: threading.Event, waiter: Waiter) -> None:
        while not stop_event.is_set():
            try:
                n = self.step()
            except StaleLeaseError:
                raise
            except Exception:  # keep the last good (published) estimate, rebuild from the store and retry
                log.exception("slam worker: batch after arrival %d failed; restoring from the store", self.last_arrival)
                stop_event.wait(1.0)
                self.restore()
                continue
            if n == 0:
                waiter.wait(self.config.poll_interval_s, self.config.wake_fallback_s, stop_event)


def _labels(k: KeyframeRecord) -> np.ndarray | None:
    return None if k.scan_labels is None else np.frombuffer(k.scan_labels, dtype="<u4")


def run_worker(settings_or_url, stop_event: threading.Event | None = None, config: SlamConfig | None = None,
               wait: bool = False) -> None:
    """Run the worker until ``stop_event`` is set (the entry point of ``urbansg slam``)."""
    from graph_store import open_store

    url = settings_or_url if isinstance(settings_or_url, str) else settings_or_url.db
    stop_event = stop_event or threading.Event()
    with open_store(url) as store:
        SlamWorker(store, config or SlamConfig()).run(stop_event, wait)
