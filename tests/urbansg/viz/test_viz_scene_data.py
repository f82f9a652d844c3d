"""What the pictures read from the store, on both backends: counts per layer as of revisions, merges and splits,
poses as of the pose revision a graph revision was built from, loop closures intra/inter agent, full history."""
from __future__ import annotations

import numpy as np
import pytest

from urbansg.core.errors import ValidationError
from urbansg.viz.scene_data import scene_as_of, scene_history
from viz_city import tiny_graph


def _layer_ids(store, revision, layer, kind=None) -> set[int]:
    return {n.node_id for n in store.nodes_as_of(revision, layer=layer) if kind is None or n.kind == kind}


def test_scene_as_of_and_history_follow_the_store(store):
    g = tiny_graph(store)
    a, b, c = g["lights"]
    scenes = {r: scene_as_of(store, g[r]) for r in ("r1", "r2", "r3")}
    for name, scene in scenes.items():  # the store's own as-of answers are the oracle
        rev = g[name]
        assert scene.graph_revision == rev and scene.current_revision == g["r3"]
        assert set(scene.statics.node_ids.tolist()) == _layer_ids(store, rev, "static")
        assert set(scene.tracks.node_ids.tolist()) == _layer_ids(store, rev, "dynamic")
        assert set(scene.intersections.node_ids.tolist()) == _layer_ids(store, rev, "road", "intersection")
        assert {r.node_id for r in scene.roads} == _layer_ids(store, rev, "road", "road")
        assert set(scene.map_keyframes.node_ids.tolist()) == _layer_ids(store, rev, "map")
    r1, r2, r3 = scenes["r1"], scenes["r2"], scenes["r3"]
    assert r1.map_keyframes.kinds == ("a",) * 6 and r1.other.kinds == ("landmark/bench",)
    assert (len(r1.statics), len(r2.statics), len(r3.statics)) == (4, 3, 4)  # merge: n -> n-1; split: back to n
    assert b in r1.statics.node_ids and b not in r2.statics.node_ids
    np.testing.assert_allclose(r2.statics.xy[list(r2.statics.node_ids).index(a)], (10.25, 5))
    assert set(g["tree_parts"]) <= set(r3.statics.node_ids.tolist())
    assert (len(r1.tracks), len(r2.tracks)) == (2, 1) and r2.tracks.parked.tolist() == [True]
    assert sorted(r1.tracks.parked.tolist()) == [False, True]
    (road,) = r1.roads
    assert road.ends == g["intersections"] and road.polyline.shape == (3, 2)
    assert r1.links == ((a, g["intersections"][0]),)
    tree_yaw = r1.statics.yaw[list(r1.statics.node_ids).index(g["tree"])]
    assert tree_yaw == pytest.approx(0.4)

    # poses: as of the pose revision each graph revision was built from
    assert (r1.pose_revision, r2.pose_revision, r3.pose_revision) == (g["p1"], g["p2"], g["p2"])
    for scene, shift in ((r1, 0.0), (r2, 5.0)):
        by_agent = {p.agent_id: p for p in scene.agents}
        assert by_agent["a"].seqs.tolist() == list(range(6)) == by_agent["b"].seqs.tolist()
        np.testing.assert_allclose(by_agent["a"].xyz[:, 0], [g["poses"][("a", s)][0, 3] for s in range(6)])
        np.testing.assert_allclose(by_agent["b"].xyz[:, 0], [g["poses"][("b", s)][0, 3] + shift for s in range(6)])
    assert [(lp.inter_agent, lp.kind) for lp in r1.loops] == [(False, "proximity")]
    assert sorted(lp.inter_agent for lp in r2.loops) == [False, True]
    inter = next(lp for lp in r2.loops if lp.inter_agent)
    assert inter.xy_source == pytest.approx((25.0, 30.0)) and inter.xy_target == pytest.approx((20.0, 0.0))

    now = scene_as_of(store)  # current graph, latest pose revision
    assert now.graph_revision == g["r3"] and now.pose_revision == g["p2"]
    assert now.counts() == r3.counts()
    for bad in (0, g["r3"] + 1, -1):
        with pytest.raises(ValidationError, match="out of range") as info:
            scene_as_of(store, bad)
        assert info.value.field == "as_of"

    # the whole history (what the viewer embeds)
    h = scene_history(store)
    assert [r.revision for r in h.revisions] == [g["r1"], g["r2"], g["r3"]]
    for info in h.revisions:  # every revision's node set and versions, rebuilt from the [valid_from, valid_to) ranges
        alive = {(v.node_id, v.version) for v in h.versions
                 if v.valid_from <= info.revision and (v.valid_to is None or v.valid_to > info.revision)}
        assert alive == {(n.node_id, n.version) for n in store.nodes_as_of(info.revision)}
        edges = {e[0] for e in h.edges if e[4] <= info.revision and (e[5] is None or e[5] > info.revision)}
        assert edges == {e.edge_id for e in store.edges_as_of(info.revision)}
    kinds = [(e.revision, e.kind) for e in h.events]
    assert (g["r2"], "merge") in kinds and (g["r3"], "split") in kinds and (g["r2"], "delete") in kinds
    assert h.latest_pose_revision == g["p2"] and h.agents == ("a", "b")
    # agent a never moved: one sample per keyframe; agent b: one per pose revision
    per_key = {}
    for p in h.poses:
        per_key.setdefault((p.agent_id, p.seq), []).append((p.pose_revision, p.x))
    assert per_key[("a", 3)] == [(g["p1"], 30.0)]
    assert per_key[("b", 3)] == [(g["p1"], 30.0), (g["p2"], 35.0)]
    assert sorted((lp[1] == lp[3], lp[6]) for lp in h.loops) == [(False, g["p2"]), (True, g["p1"])]
    for info in h.revisions:  # the thinned samples give back every revision's poses (within the 1 cm tolerance)
        pose_rev = scene_as_of(store, info.revision).pose_revision
        rebuilt = {}
        for p in sorted(h.poses, key=lambda p: p.pose_revision):
            if p.pose_revision <= pose_rev:
                rebuilt[(p.agent_id, p.seq)] = (p.x, p.y)
        truth = {(a.agent_id, int(s)): tuple(a.xyz[i, :2]) for a in scene_as_of(store, info.revision).agents
                 for i, s in enumerate(a.seqs)}
        assert rebuilt.keys() == truth.keys()
        assert all(np.hypot(*np.subtract(rebuilt[k], truth[k])) < 0.011 for k in truth)


def test_an_empty_store_gives_an_empty_scene(duckdb_url):
    from graph_store import open_store
    from graph_store.migrate import upgrade_to_head

    upgrade_to_head(duckdb_url)
    with open_store(duckdb_url) as store:
        _check_empty(store)


def _check_empty(store) -> None:
    scene = scene_as_of(store)
    assert scene.bounds() is None and scene.graph_revision == 0 and scene.pose_revision is None
    assert sum(scene.counts().values()) == 0
    with pytest.raises(ValidationError, match="no graph revision"):
        scene_as_of(store, 1)
    h = scene_history(store)
    assert (h.versions, h.poses, h.revisions) == ((), (), ())
