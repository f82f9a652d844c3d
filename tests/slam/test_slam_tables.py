"""The SLAM worker's tables (migration 0002) on DuckDB and PostgreSQL."""
from __future__ import annotations

import numpy as np
import pytest

from graph_store import slam_tables
from urbansg.core.records import LoopEdge
from graph_store.migrate import downgrade_engine, head_revision, upgrade_engine
from urbansg.core.records import AgentTransformRecord, KeyframePoseRecord
from helpers import keyframe_record, random_pose


def test_a_batch_commits_revision_keyframes_and_edges_together(store):
    rng = np.random.default_rng(0)
    store.register_agent("a1")
    store.register_agent("a2")
    store.write_ingest([keyframe_record(a, s, rng) for a in ("a1", "a2") for s in range(3)])
    kfs = store.keyframes_after(0, limit=10, with_scans=False)
    desc = np.arange(1200, dtype="<f4").tobytes()
    consumed = [slam_tables.SlamKeyframeRow(k.arrival, i, k.agent_id, k.seq, desc) for i, k in enumerate(kfs[:4])]
    T_edge = random_pose(rng)
    edge = LoopEdge(kfs[3].arrival, "a1", 0, "a2", 0, T_edge, "scancontext", 0.12, 0.3, 0.9, True, edge_id=0)
    poses = {(k.agent_id, k.seq): random_pose(rng) for k in kfs[:4]}
    rev1 = slam_tables.commit_slam_batch(
        store, "map_join", [AgentTransformRecord("a1", "map-a1", np.eye(4)), AgentTransformRecord("a2", "map-a1", T_edge)],
        [KeyframePoseRecord(a, s, T) for (a, s), T in poses.items()], {"keyframes": 4}, consumed, [edge])
    moved = random_pose(rng)
    rev2 = slam_tables.commit_slam_batch(store, "keyframes", [], [KeyframePoseRecord("a1", 0, moved)], {}, [], [])
    assert rev2 == rev1 + 1
    assert slam_tables.last_consumed_arrival(store) == kfs[3].arrival
    assert [(c.agent_id, c.seq, c.descriptor) for c in slam_tables.consumed_keyframes(store)] == \
        [(c.agent_id, c.seq, desc) for c in consumed]
    (stored,) = slam_tables.loop_edges(store)
    np.testing.assert_allclose(stored.T_target_source, T_edge, atol=1e-9)
    assert (stored.kind, stored.joined, stored.sc_distance) == ("scancontext", True, pytest.approx(0.12))
    latest = slam_tables.latest_keyframe_poses(store)
    np.testing.assert_allclose(latest[("a1", 0)], moved, atol=1e-9)  # the delta of rev2 wins
    np.testing.assert_allclose(latest[("a2", 0)], poses[("a2", 0)], atol=1e-9)
    revision = store.latest_pose_revision()
    assert revision.revision == rev2 and [k.seq for k in revision.keyframes] == [0]
    assert {a.map_id for a in store.pose_revisions_after(0)[0].agents} == {"map-a1"}


def test_a_failed_batch_writes_nothing(store):
    rng = np.random.default_rng(1)
    store.register_agent("a1")
    store.write_ingest([keyframe_record("a1", 0, rng)])
    bad = [slam_tables.SlamKeyframeRow(1, 0, "a1", 99, b"x")]  # no such keyframe: the foreign key refuses it
    with pytest.raises(Exception):
        slam_tables.commit_slam_batch(store, "keyframes", [], [], {}, bad, [])
    assert store.latest_pose_revision() is None
    assert slam_tables.last_consumed_arrival(store) == 0


def test_migration_0002_downgrades_and_upgrades(store):
    assert downgrade_engine(store.engine, "0001") == "0001"
    assert upgrade_engine(store.engine, "0002") == "0002"
    assert upgrade_engine(store.engine) == head_revision()
    assert slam_tables.last_consumed_arrival(store) == 0
