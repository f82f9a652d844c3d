"""The scene-graph builder against a real store (both backends): merges and splits caused by pose revisions,
observations that wait for a pose, the move threshold, restarts, and the history invariants."""
from __future__ import annotations

import numpy as np
import pytest

from scenegraph.builder import SceneGraphBuilder
from urbansg.core.scenegraph_config import BuilderParams, SceneGraphConfig
from sg_store_data import batch, ingest, keyframes, pose, publish, static

LIGHT = (10.0, 2.0, 3.0)  # where both agents see the light, in their keyframe frames


def static_nodes(store, revision=None) -> dict[int, tuple]:
    return {n.node_id: n.position for n in store.nodes_as_of(revision, layer="static")}


@pytest.fixture
def two_agents(store):
    """a1 and a2 each see the same traffic light from keyframe 0; a2's map starts 500 m away."""
    for a in ("a1", "a2"):
        store.register_agent(a)
        ingest(store, keyframes(a, [0]) + [batch(a, 0, [static("traffic signal", LIGHT)])])
    return store


def test_join_merges_and_undoing_it_splits(two_agents):
    store, builder = two_agents, SceneGraphBuilder(two_agents)
    publish(store, {("a1", 0): pose(), ("a2", 0): pose(500, 200)})
    first = builder.step()
    assert first.events == {"create": 2} and first.keyframes_moved == 2
    before = static_nodes(store)
    assert sorted(p[:2] for p in before.values()) == [(10.0, 2.0), (510.0, 202.0)]

    joined = publish(store, {("a2", 0): pose()}, "map_join")
    report = builder.step()
    assert report.events == {"merge": 1} and report.keyframes_moved == 1
    (merge,) = [e for e in store.events(first.revisions[-1]) if e.kind == "merge"]
    assert (merge.cause_kind, merge.cause_ref) == ("pose_revision", str(joined))
    roles = {role: n for n, role in merge.nodes}
    assert set(roles.values()) == set(before) and set(static_nodes(store)) == {roles["survivor"]}
    assert np.allclose(static_nodes(store)[roles["survivor"]], LIGHT)
    assert store.node_members(roles["survivor"]) == store.node_members(roles["survivor"], first.revisions[-1]) | \
        store.node_members(roles["absorbed"], first.revisions[-1])

    undone = publish(store, {("a2", 0): pose(500, 200)}, "join_undone")
    report = builder.step()
    assert report.events == {"split": 1}
    (split,) = [e for e in store.events(report.revisions[0] - 1) if e.kind == "split"]
    assert split.cause_ref == str(undone) and (roles["survivor"], "source") in split.nodes
    assert sorted(p[:2] for p in static_nodes(store).values()) == [(10.0, 2.0), (510.0, 202.0)]
    assert SceneGraphBuilder(store).step().revisions == ()  # a restart after a split finds the same parts


def test_maps_not_yet_joined_keep_their_objects_apart_until_the_join(two_agents, tmp_path):
    """Both agents' frames start at the identity: the light is at the same numbers in both maps, but their
    relative pose is unknown, so it is two objects; the join (a2's map becomes a1's, poses unchanged) merges
    them, caused by that revision; a restarted builder sees the same."""
    store, builder = two_agents, SceneGraphBuilder(two_agents)
    publish(store, {("a1", 0): pose(), ("a2", 0): pose()}, maps={"a1": "map-a1", "a2": "map-a2"})
    assert builder.step().events == {"create": 2}
    assert SceneGraphBuilder(store).step().revisions == ()  # a restart places them in their maps too
    joined = publish(store, {}, "map_join", maps={"a1": "map-a1", "a2": "map-a1"})
    report = builder.step()
    assert report.events == {"merge": 1}
    (merge,) = [e for e in store.events(report.revisions[0] - 1) if e.kind == "merge"]
    assert merge.cause_ref == str(joined) and len(static_nodes(store)) == 1
    assert SceneGraphBuilder(store).step().revisions == ()


def test_observations_wait_for_a_pose_and_small_moves_are_ignored(store):
    store.register_agent("a1")
    ingest(store, keyframes("a1", [0, 1]) + [batch("a1", 0, [static("tree", (5, 0, 2), (2, 2, 4))]),
                                             batch("a1", 1, [static("tree", (5, 0, 2), (2, 2, 4))])])
    builder = SceneGraphBuilder(store)
    publish(store, {("a1", 0): pose()})
    assert builder.step().events == {"create": 1}  # keyframe 1 has no pose yet: its tree waits
    rev = publish(store, {("a1", 1): pose(0.5, 0)})
    report = builder.step()
    assert report.events == {"update": 1} and report.observations_placed == 1
    assert report.map_events == {"create": 1}  # keyframe 1's map node, in the pose revision's own graph revision
    infos = {g.cause_kind: g for g in store.graph_revisions() if g.revision in report.revisions}
    assert set(infos) == {"pose_revision", "observation"} and infos["observation"].pose_revision == rev
    (node,) = static_nodes(store)
    assert len(store.node_members(node)) == 2
    publish(store, {("a1", 0): pose(0.001, 0), ("a1", 1): pose(0.5, 0, 0.0005)})  # below both thresholds
    quiet = builder.step()
    assert quiet.revisions == () and quiet.keyframes_moved == 0 and quiet.pose_revisions == 1
    # drifting in small steps: applied once the sum passes the threshold, and a restart replays the same
    for x in (0.03, 0.06):
        publish(store, {("a1", 0): pose(x, 0)})
        builder.step()
    assert store.nodes_as_of(layer="static")[0].position[0] == pytest.approx(5.25 + 0.03)  # median of 5.06, 5.5
    assert SceneGraphBuilder(store).step().revisions == ()


def test_restarted_builder_writes_nothing_and_keeps_identities(two_agents):
    store = two_agents
    publish(store, {("a1", 0): pose(), ("a2", 0): pose(500, 200)})
    SceneGraphBuilder(store).step()
    counts = (len(store.graph_revisions()), len(store.events()))
    created = set(static_nodes(store))
    again = SceneGraphBuilder(store).step()  # a new process over the same store
    assert again.revisions == () and again.events == {}
    assert (len(store.graph_revisions()), len(store.events())) == counts
    publish(store, {("a2", 0): pose()})
    report = SceneGraphBuilder(store).step()
    assert report.events == {"merge": 1}
    (merge,) = [e for e in store.events() if e.kind == "merge"]
    assert {n for n, _ in merge.nodes} == created  # the restarted builder merged the nodes the first one made


def _replay(store) -> None:
    """Events + versions alone reproduce every revision's node set; every new version has its event."""
    events = store.events()
    alive: set[int] = set()
    for info in store.graph_revisions():
        r = info.revision
        here = [e for e in events if e.revision == r]
        ended = set()
        for e in here:
            by_role: dict[str, list[int]] = {}
            for n, role in e.nodes:
                by_role.setdefault(role, []).append(n)
            assert e.cause_kind == info.cause_kind
            if e.kind == "create":
                alive |= set(by_role["subject"])
            elif e.kind == "merge":
                assert set(by_role["survivor"]) <= alive
                alive -= set(by_role["absorbed"])
                ended |= set(by_role["absorbed"])
            elif e.kind == "split":
                assert set(by_role["source"]) <= alive
                alive |= set(by_role["part"])
            elif e.kind == "delete":
                alive -= set(by_role["subject"])
                ended |= set(by_role["subject"])
            else:
                assert set(by_role["subject"]) <= alive
        nodes = store.nodes_as_of(r)
        assert alive == {n.node_id for n in nodes}, r
        started = {n.node_id for n in nodes if n.valid_from == r}
        assert started == {n for e in here for n, _ in e.nodes} - ended, r


def _snapshot(store):
    revs = [g.revision for g in store.graph_revisions()]
    return {r: ([(n.node_id, n.version, n.position) for n in store.nodes_as_of(r)],
                [(e.edge_id, e.source, e.target) for e in store.edges_as_of(r)],
                {n.node_id: store.node_members(n.node_id, r) for n in store.nodes_as_of(r)}) for r in revs}


def _world_medians_hold(store, conn_poses) -> None:
    """Independent oracle: each static node sits at the median of its members' world centres."""
    with store.read() as conn:
        obs = {r.obs_id: (r.agent_id, r.keyframe_seq, np.array([r.box_cx, r.box_cy, r.box_cz]))
               for r in conn.exec_driver_sql("SELECT obs_id, agent_id, keyframe_seq, box_cx, box_cy, box_cz "
                                             "FROM observations")}
    for n in store.nodes_as_of(layer="static"):
        centres = [conn_poses[(a, s)][:3, :3] @ c + conn_poses[(a, s)][:3, 3]
                   for a, s, c in (obs[o] for o in store.node_members(n.node_id))]
        assert np.allclose(np.median(centres, axis=0), n.position)


def test_history_replays_and_as_of_answers_never_change(two_agents):
    store, builder = two_agents, SceneGraphBuilder(two_agents)
    ingest(store, keyframes("a1", [1]) + [batch("a1", 1, [static("traffic light", (10.1, 2.0, 3.0))])])
    poses = {("a1", 0): pose(), ("a2", 0): pose(500, 200), ("a1", 1): pose()}
    publish(store, poses)
    builder.step()
    _world_medians_hold(store, poses)
    frozen = _snapshot(store)
    for moved in ({("a2", 0): pose()}, {("a2", 0): pose(500, 200)}, {("a1", 1): pose(0.2, 0)},
                  {("a1", 0): pose(40, 0), ("a1", 1): pose(40, 0)}):
        publish(store, moved)
        poses.update(moved)
        builder.step()
        _world_medians_hold(store, poses)
    after = _snapshot(store)
    assert {r: after[r] for r in frozen} == frozen
    kinds = {e.kind for e in store.events()}
    assert {"create", "merge", "split", "retransform"} <= kinds
    _replay(store)


def test_a_join_that_merges_and_places_waiting_observations_on_the_same_node(store):
    """One pose revision writes two graph revisions (the moves, then the observations that waited for a pose);
    both change the merged node, so the second must see the first's version (regression: duplicate version key)."""
    for a in ("a1", "a2"):
        store.register_agent(a)
    ingest(store, keyframes("a1", [0]) + [batch("a1", 0, [static("traffic signal", LIGHT)])])
    ingest(store, keyframes("a2", [0, 1]) + [batch("a2", 0, [static("traffic light", LIGHT)]),
                                             batch("a2", 1, [static("traffic light", LIGHT)])])
    builder = SceneGraphBuilder(store)
    publish(store, {("a1", 0): pose(), ("a2", 0): pose(500, 200)})  # a2/1 has no pose yet: its light waits
    assert builder.step().events == {"create": 2}
    publish(store, {("a2", 0): pose(), ("a2", 1): pose()}, "map_join")
    report = builder.step()
    assert report.events == {"merge": 1, "update": 1}
    (node,) = static_nodes(store)
    assert [v.version for v in store.node_history(node).versions] == [1, 2, 3]
    assert len(store.node_members(node)) == 3
    assert SceneGraphBuilder(store).step().revisions == ()
