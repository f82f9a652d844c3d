"""The store contract: every backend (DuckDB, PostgreSQL) must pass this same suite."""
from __future__ import annotations

import numpy as np
import pytest
import sqlalchemy as sa

from graph_store import open_store
from graph_store.migrate import current_revision, downgrade_engine, head_revision, upgrade_engine, upgrade_to_head
from urbansg.core.records import AgentTransformRecord, Box3, KeyframePoseRecord, WriteStatus
from helpers import keyframe_record, observation_batch
from urbansg.core.errors import InvariantError, NotFoundError, SchemaVersionError


def test_empty_database_is_refused_with_upgrade_hint(empty_store_url):
    with pytest.raises(SchemaVersionError, match="urbansg db upgrade --db"):
        open_store(empty_store_url)


def test_migrations_up_from_empty_down_and_up_again(empty_store_url):
    assert upgrade_to_head(empty_store_url) == head_revision()
    assert current_revision(empty_store_url) == head_revision()
    store = open_store(empty_store_url)
    try:
        assert downgrade_engine(store.engine, "base") == "base"
        with store.engine.connect() as conn:
            assert "keyframes" not in sa.inspect(conn).get_table_names()
        assert upgrade_engine(store.engine) == head_revision()
    finally:
        store.close()
    open_store(empty_store_url).close()


def test_keyframes_roundtrip_exactly(store):
    rng = np.random.default_rng(1)
    store.register_agent("a1", "test car")
    records = [keyframe_record("a1", seq, rng) for seq in range(5)]
    outcomes = store.write_ingest(records)
    assert [o.status for o in outcomes] == [WriteStatus.STORED] * 5
    assert store.keyframe_counts() == {"a1": 5}
    back = store.get_keyframe("a1", 3)
    assert back.scan_xyzi == records[3].scan_xyzi
    np.testing.assert_allclose(back.T_odom_keyframe, records[3].T_odom_keyframe, atol=1e-12)
    arrivals = [k.arrival for k in store.keyframes_after(0)]
    assert arrivals == sorted(arrivals) and len(set(arrivals)) == 5
    assert store.get_agent("a1").last_keyframe_seq == 4


def test_idempotency_duplicates_conflicts_and_unknowns(store):
    rng = np.random.default_rng(2)
    store.register_agent("a1")
    first = keyframe_record("a1", 0, rng)
    other = keyframe_record("a1", 0, rng)  # same key, different content
    unknown = keyframe_record("ghost", 0, rng)
    orphan = observation_batch("a1", 99)
    outcomes = store.write_ingest([first, first, other, unknown, orphan])
    assert [o.status for o in outcomes] == [WriteStatus.STORED, WriteStatus.DUPLICATE, WriteStatus.CONFLICT,
                                            WriteStatus.UNKNOWN_AGENT, WriteStatus.MISSING_KEYFRAME]
    assert [o.status for o in store.write_ingest([first])] == [WriteStatus.DUPLICATE]
    assert store.count_rows("keyframes") == 1
    assert store.count_rows("observations") == 0


def test_observations_refer_to_stored_keyframes(store):
    rng = np.random.default_rng(3)
    store.register_agent("a1")
    outcomes = store.write_ingest([keyframe_record("a1", 0, rng), observation_batch("a1", 0, 0),
                                   observation_batch("a1", 0, 1)])
    assert all(o.status is WriteStatus.STORED for o in outcomes)
    assert store.count_rows("observations") == 4
    with store.read() as conn:
        kinds = conn.execute(sa.text("SELECT kind, label, track_instance_id FROM observations ORDER BY obs_id")).all()
    assert [tuple(k) for k in kinds[:2]] == [("static", "traffic light", None), ("dynamic", "car", 7)]


def test_failed_transaction_writes_nothing(store):
    rng = np.random.default_rng(4)
    store.register_agent("a1")
    good = keyframe_record("a1", 0, rng)
    with pytest.raises(Exception):
        with store.write() as conn:
            from graph_store.store import _IngestPlan

            _IngestPlan(conn, [good]).execute()
            conn.execute(sa.text("INSERT INTO agents (agent_id, registered_at) VALUES ('a1', 0)"))  # PK violation
    assert store.count_rows("keyframes") == 0


def test_pose_revisions_roundtrip(store):
    rng = np.random.default_rng(5)
    store.register_agent("a1")
    store.write_ingest([keyframe_record("a1", s, rng) for s in range(3)])
    T = np.eye(4)
    T[:3, 3] = (500.0, 200.0, 0.0)
    rev = store.write_pose_revision("loop_closure", [AgentTransformRecord("a1", "map-a1", T)],
                                    [KeyframePoseRecord("a1", s, T) for s in range(3)], {"iterations": 4})
    got = store.latest_pose_revision()
    assert got.revision == rev and got.cause == "loop_closure" and got.diagnostics == {"iterations": 4}
    np.testing.assert_allclose(got.agents[0].T_world_odom, T, atol=1e-12)
    assert [k.seq for k in got.keyframes] == [0, 1, 2]
    assert store.pose_revisions_after(rev) == []
    assert store.latest_pose_revision(["nobody"]).agents == ()


def _build_history(store):
    """A small scene-graph history exercising every event kind; returns the node ids."""
    with store.graph_revision("observation", "kf:a1/0") as g:
        road = g.create_node("road", "intersection", position=(0, 0, 0), label="intersection")
        a = g.create_node("static", "object", position=(1, 1, 0), label="tree", box=Box3((1, 1, 0), (1, 1, 4)))
        b = g.create_node("static", "object", position=(1.2, 1, 0), label="tree")
        g.add_edge(a, road, "on")
    with store.graph_revision("pose_revision", "1", pose_revision=1) as g:
        g.retransform_node(a, position=(1.1, 1.0, 0.0))
        g.merge_nodes(a, [b], label="tree")
    with store.graph_revision("pose_revision", "2", pose_revision=2) as g:
        parts = g.split_node(a, [{"position": (1, 1, 0)}, {"position": (9, 9, 0)}])
        g.update_node(road, label="junction", attributes={"degree": 4})
    with store.graph_revision("manual", "cleanup") as g:
        g.delete_node(parts[1])
    return road, a, b, parts[1]


def _all_versions(store):
    with store.read() as conn:
        return conn.execute(sa.text("SELECT node_id, version, valid_from, valid_to FROM graph_node_versions")).all()


def test_version_ranges_never_overlap(store):
    _build_history(store)
    by_node: dict[int, list] = {}
    for row in _all_versions(store):
        by_node.setdefault(row.node_id, []).append(row)
    for node_id, versions in by_node.items():
        versions.sort(key=lambda r: r.valid_from)
        assert [v.version for v in versions] == list(range(1, len(versions) + 1))
        for earlier, later in zip(versions, versions[1:]):
            assert earlier.valid_to is not None and earlier.valid_to <= later.valid_from, node_id
        assert sum(v.valid_to is None for v in versions) <= 1


def test_history_and_events_of_every_kind(store):
    road, a, b, c = _build_history(store)
    kinds = [e.kind for e in store.events()]
    assert kinds == ["create", "create", "create", "retransform", "merge", "split", "update", "delete"]
    merge = next(e for e in store.events() if e.kind == "merge")
    assert set(merge.nodes) == {(a, "survivor"), (b, "absorbed")} and merge.cause_kind == "pose_revision"
    history = store.node_history(a)
    assert [v.version for v in history.versions] == [1, 2, 3]
    assert [e.kind for e in history.events] == ["create", "retransform", "merge", "split"]
    assert store.node_history(road).versions[-1].attributes == {"degree": 4}
    with pytest.raises(NotFoundError):
        store.node_history(10**9)


def test_as_of_reads_are_stable_after_later_writes(store):
    _build_history(store)
    snapshot = {rev.revision: store.nodes_as_of(rev.revision) for rev in store.graph_revisions()}
    edges = {rev: store.edges_as_of(rev) for rev in snapshot}
    with store.graph_revision("observation", "later") as g:
        for node in store.nodes_as_of():
            g.update_node(node.node_id, label="changed")
        g.create_node("static", "object", position=(5, 5, 5), label="pole")
    for rev, nodes in snapshot.items():
        assert store.nodes_as_of(rev) == nodes
        assert store.edges_as_of(rev) == edges[rev]
    assert all(n.label in ("changed", "pole") for n in store.nodes_as_of())


def test_deleted_nodes_cannot_change_and_bad_events_are_refused(store):
    road, a, b, c = _build_history(store)
    with pytest.raises(NotFoundError):
        with store.graph_revision("manual") as g:
            g.update_node(c, label="ghost")
    with pytest.raises(InvariantError):
        with store.graph_revision("manual") as g:
            g.record_event("teleport", [(road, "subject")])
    assert store.nodes_as_of() == store.nodes_as_of(store.current_graph_revision())


@pytest.mark.parametrize("statement", [
    "UPDATE graph_events SET cause_ref = 'forged'",
    "DELETE FROM graph_events",
    "UPDATE graph_event_nodes SET role = 'forged'",
    "DELETE FROM graph_event_nodes",
])
def test_event_log_rejects_update_and_delete(store, statement):
    _build_history(store)
    before = store.events()
    with pytest.raises(sa.exc.DBAPIError):
        with store.engine.begin() as conn:
            conn.exec_driver_sql(statement)
    assert store.events() == before


def test_spatial_functions_are_available(store):
    with store.read() as conn:
        assert conn.exec_driver_sql("SELECT ST_Distance(ST_Point(0, 0), ST_Point(3, 4))").scalar_one() == 5.0


@pytest.mark.postgres
def test_postgres_refuses_overlapping_versions_in_the_database(pg_url):
    upgrade_to_head(pg_url)
    with open_store(pg_url) as store:
        road, *_ = _build_history(store)
        with pytest.raises(sa.exc.IntegrityError):
            with store.engine.begin() as conn:
                conn.exec_driver_sql(f"INSERT INTO graph_node_versions (node_id, version, valid_from, x, y, z) "
                                     f"VALUES ({road}, 99, 1, 0, 0, 0)")


def test_diff_between_revisions_matches_the_as_of_states(store):
    road, a, b, c = _build_history(store)
    revisions = [r.revision for r in store.graph_revisions()]
    for r1, r2 in zip(revisions, revisions[1:]):
        diff = store.diff(r1, r2)
        before = {n.node_id: n for n in store.nodes_as_of(r1)}
        after = {n.node_id: n for n in store.nodes_as_of(r2)}
        assert {n.node_id for n in diff.added} == after.keys() - before.keys()
        assert {n.node_id for n in diff.removed} == before.keys() - after.keys()
        assert {x.node_id for x, _ in diff.changed} == {i for i in before.keys() & after.keys()
                                                        if before[i] != after[i]}
        assert {e.revision for e in diff.events} == {r2}
    merge = store.diff(revisions[0], revisions[1])
    assert [n.node_id for n in merge.removed] == [b] and [x.node_id for x, _ in merge.changed] == [a]
