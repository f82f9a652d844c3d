"""Issue 14 at the builder level (both backends): a pose revision that separates a wrongly merged static object
writes a split caused by that revision, the judge calls it right; evidence attributes are stored and the
evaluation scores only confirmed objects."""
from __future__ import annotations

import numpy as np

from urbansg.evaluation.report import judge_events, read_inputs
from scenegraph.builder import SceneGraphBuilder
from sg_store_data import batch, ingest, keyframes, pose, publish, static

TREE = (10.0, 2.0, 2.0)  # where each agent sees "its" tree, in its keyframe frames
SIZE = (3.0, 3.0, 4.0)


def static_nodes(store):
    return {n.node_id: n for n in store.nodes_as_of(layer="static")}


def test_a_loop_closure_that_corrects_drift_splits_a_wrongly_merged_object(store):
    for a in ("a1", "a2"):
        store.register_agent(a)
        ingest(store, keyframes(a, [0, 1, 2]) + [batch(a, k, [static("tree", TREE, SIZE)]) for k in range(3)])
    builder = SceneGraphBuilder(store)
    # a2 truly stands 8 m further along x (its tree is another tree), but its drifted odometry puts it on a1
    publish(store, {**{("a1", k): pose() for k in range(3)}, **{("a2", k): pose() for k in range(3)}}, "map_join")
    builder.step()
    (merged,) = static_nodes(store)
    assert len(store.node_members(merged)) == 6  # the wrong merge: two trees as one object
    corrected = publish(store, {("a2", k): pose(8.0, 0.0) for k in range(3)}, "loop_closure")
    report = builder.step()
    assert report.events == {"split": 1}
    (split,) = [e for e in store.events() if e.kind == "split"]
    assert (split.cause_kind, split.cause_ref) == ("pose_revision", str(corrected))
    assert (merged, "source") in split.nodes
    nodes = static_nodes(store)
    assert sorted(round(n.position[0], 6) for n in nodes.values()) == [10.0, 18.0]
    assert all(n.attributes["confirmed"] and n.attributes["n_keyframes"] == 3 for n in nodes.values())
    # the existing judge: each observation's ground-truth instance = its agent's tree
    instance_of = {o: (1 if round(n.position[0]) == 10 else 2) for nid, n in nodes.items() for o in store.node_members(nid)}
    assert judge_events(store, instance_of)["split"] == (1, 1)
    assert SceneGraphBuilder(store).step().revisions == ()  # a restart finds the same parts


def test_evidence_is_stored_and_only_confirmed_objects_are_scored(store):
    store.register_agent("a1")
    ingest(store, keyframes("a1", [0, 1, 2, 3]) +
           [batch("a1", k, [static("tree", TREE, SIZE)]) for k in range(3)] +
           [batch("a1", 3, [static("traffic sign", (-20.0, 5.0, 1.5), (0.1, 0.7, 2.5))])])  # seen once
    publish(store, {("a1", k): pose() for k in range(4)})
    SceneGraphBuilder(store).step()
    nodes = sorted(static_nodes(store).values(), key=lambda n: n.label)
    assert [(n.label, n.attributes["confirmed"], n.attributes["n_keyframes"]) for n in nodes] == \
        [("traffic sign", False, 1), ("tree", True, 3)]
    sign, tree = nodes
    assert np.isclose(sign.attributes["existence"], 0.9) and np.isclose(tree.attributes["existence"], 1 - 0.1 ** 3)
    assert tree.attributes["class_votes"] == {"tree": 2.7}
    assert [n.label for n in read_inputs(store).static_nodes] == ["tree"]  # the candidate is kept, not scored
