"""The SLAM worker's tables (migration 0002): consumed keyframes with descriptors, accepted loop edges.

``commit_slam_batch`` writes a pose revision (same rows as ``Store.write_pose_revision``) together
with the batch's slam rows in ONE transaction: a crash leaves either all of a batch or none of it.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import sqlalchemy as sa

from graph_store.bulk import bulk_insert
from graph_store.notify import notify
from graph_store.store import insert_pose_revision
from graph_store.worker_lock import check_lease
from graph_store.columns import POSE_FIELDS, pose_columns, pose_from_row
from urbansg.core.records import AgentTransformRecord, KeyframePoseRecord, LoopEdge


@dataclass(frozen=True)
class SlamKeyframeRow:
    arrival: int
    node_key: int
    agent_id: str
    seq: int
    descriptor: bytes


def commit_slam_batch(store, cause: str, agents: Sequence[AgentTransformRecord],
                      keyframes: Sequence[KeyframePoseRecord], diagnostics: dict,
                      consumed: Sequence[SlamKeyframeRow], edges: Sequence[LoopEdge], lease=None) -> int:
    """One revision and the rows it consumed, in one transaction; refused (StaleLeaseError, nothing written)
    when ``lease`` (graph_store.worker_lock.Lease) is no longer the SLAM role's current one."""
    with store.write() as conn:
        check_lease(conn, lease)
        notify(conn, "pose_revisions")
        revision = insert_pose_revision(conn, cause, agents, keyframes, diagnostics)
        bulk_insert(conn, "slam_keyframes", {
            "arrival": [r.arrival for r in consumed], "node_key": [r.node_key for r in consumed],
            "agent_id": [r.agent_id for r in consumed], "seq": [r.seq for r in consumed],
            "revision": [revision] * len(consumed), "descriptor": [r.descriptor for r in consumed]})
        bulk_insert(conn, "slam_loop_edges", {
            "edge_id": [e.edge_id for e in edges], "query_arrival": [e.query_arrival for e in edges],
            "target_agent": [e.target_agent for e in edges], "target_seq": [e.target_seq for e in edges],
            "source_agent": [e.source_agent for e in edges], "source_seq": [e.source_seq for e in edges],
            **pose_columns("target_source", [e.T_target_source for e in edges]), "kind": [e.kind for e in edges],
            "sc_distance": [None if e.sc_distance is None or math.isnan(e.sc_distance) else e.sc_distance
                            for e in edges],
            "fitness": [e.fitness for e in edges], "inlier_ratio": [e.inlier_ratio for e in edges],
            "joined": [bool(e.joined) for e in edges], "revision": [revision] * len(edges)})
    return revision


def consumed_keyframes(store, limit: int | None = None) -> list[SlamKeyframeRow]:
    """Every keyframe the worker has consumed, in arrival order."""
    with store.read() as conn:
        rows = conn.execute(sa.text("SELECT arrival, node_key, agent_id, seq, descriptor FROM slam_keyframes "
                                    "ORDER BY arrival" + (f" LIMIT {int(limit)}" if limit else ""))).all()
    return [SlamKeyframeRow(r.arrival, r.node_key, r.agent_id, r.seq, bytes(r.descriptor)) for r in rows]


def last_consumed_arrival(store) -> int:
    with store.read() as conn:
        return int(conn.execute(sa.text("SELECT coalesce(max(arrival), 0) FROM slam_keyframes")).scalar_one())


def loop_edges(store) -> list[LoopEdge]:
    with store.read() as conn:
        rows = conn.execute(sa.text("SELECT * FROM slam_loop_edges ORDER BY edge_id")).all()
    return [loop_edge_of_row(r) for r in rows]


def loop_edge_of_row(r) -> LoopEdge:
    """A row of slam_loop_edges as the one loop-edge type."""
    return LoopEdge(int(r.query_arrival), r.target_agent, int(r.target_seq), r.source_agent, int(r.source_seq),
                    pose_from_row(r, "target_source"), r.kind,
                    float("nan") if r.sc_distance is None else float(r.sc_distance), float(r.fitness),
                    float(r.inlier_ratio), bool(r.joined), int(r.edge_id))


def latest_keyframe_poses(store) -> dict[tuple[str, int], np.ndarray]:
    """Each keyframe's newest published T_world_keyframe (revisions store deltas)."""
    cols = ", ".join(f"kp.world_{n}" for n in POSE_FIELDS)
    with store.read() as conn:
        rows = conn.execute(sa.text(
            f"SELECT kp.agent_id, kp.seq, {cols} FROM keyframe_poses kp JOIN "
            "(SELECT agent_id, seq, max(revision) AS revision FROM keyframe_poses GROUP BY agent_id, seq) newest "
            "ON kp.agent_id = newest.agent_id AND kp.seq = newest.seq AND kp.revision = newest.revision")).all()
    return {(r.agent_id, int(r.seq)): pose_from_row(r, "world") for r in rows}
