"""evaluation/report.py on hand-built runs, against independent oracles (scipy optimisation, hand counts)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import minimize

from evaluation.groundtruth import GroundTruth, GtObject, turned_junctions
from evaluation.report import (LoopEdge, ReportInputs, StaticNode, compute_report, judge_events, majority_instance, move_box,
                               merge_is_right, split_is_right, umeyama_ground_plane)
from graph_store.records import Box3
from scenegraph.boxes import GroundBox


def pose(x, y, yaw, z=0.0):
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:3, 3] = x, y, z
    return T


def l_route(n=60, step=4.0, x0=0.0, y0=0.0):
    """East for n/2 keyframes, then a left turn and north: (poses, turn corner)."""
    half = n // 2
    poses = [pose(x0 + i * step, y0, 0.0) for i in range(half)]
    corner = (x0 + half * step, y0)
    poses += [pose(corner[0], y0 + (i + 1) * step, math.pi / 2) for i in range(n - half)]
    return poses, corner


@pytest.fixture
def run():
    """Two agents on L-shaped routes; the estimate is the ground truth in another frame (yaw 0.7, shift),
    with a known error on agent1's keyframes; objects along the routes; one loop edge right, one wrong."""
    rng = np.random.default_rng(4)
    gt = {}
    for agent, (x0, y0) in (("a0", (0.0, 0.0)), ("a1", (-40.0, -4.0))):
        poses, _ = l_route(x0=x0, y0=y0)
        gt.update({(agent, i): T for i, T in enumerate(poses)})
    T_est_gt = pose(300.0, -50.0, 0.7, z=2.0)
    noise = {k: (rng.normal(0, 0.3, 3) if k[0] == "a1" else np.zeros(3)) for k in gt}
    est = {}
    for k, T in gt.items():
        E = T_est_gt @ T
        E[:3, 3] += noise[k]
        est[k] = E
    objects = tuple(GtObject(i, cls, GroundBox((10.0 * i, 6.0, 1.0), (1.0, 1.0, 3.0), 0.0))
                    for i, cls in enumerate(["tree", "tree", "traffic sign", "traffic light", "tree"], start=1))
    moved = lambda b: GroundBox(tuple((T_est_gt @ np.array([*b.center, 1.0]))[:3]), b.size, b.yaw + 0.7)
    nodes = (StaticNode("tree", moved(objects[0].box), frozenset({"a0", "a1"})),
             StaticNode("tree", moved(objects[1].box), frozenset({"a0"})),
             StaticNode("traffic sign", moved(objects[2].box), frozenset({"a0", "a1"})),
             StaticNode("tree", moved(GroundBox((500.0, 500.0, 1.0), (1, 1, 3), 0.0)), frozenset({"a1"})))  # false positive
    junctions = np.array([[120.0, 0.0], [80.0, -4.0], [1000.0, 1000.0]])  # the two corners and one far away
    trajectories = {a: np.array([gt[k][:2, 3] for k in sorted(gt) if k[0] == a]) for a in ("a0", "a1")}
    predicted = np.array([(T_est_gt @ np.array([120.0, 3.0, 0.0, 1.0]))[:2], [900.0, 900.0]])
    right = LoopEdge(("a0", 10), ("a1", 20), np.linalg.inv(gt[("a0", 10)]) @ gt[("a1", 20)])
    wrong = LoopEdge(("a0", 5), ("a0", 40), np.linalg.inv(gt[("a0", 5)]) @ gt[("a0", 40)] @ pose(2.0, 0.0, 0.0))
    inputs = ReportInputs(est, {"a0": "m", "a1": "m"}, (right, wrong), nodes, predicted, (True, False, False),
                          {"merge": 2, "split": 1, "create": 9})
    truth = GroundTruth(gt, objects, frozenset({1, 2, 3, 4}), frozenset({1, 3}), junctions, trajectories)
    return inputs, truth, est, gt


def test_ate_equals_the_best_rigid_fit_found_by_brute_force(run):
    inputs, truth, est, gt = run
    report = compute_report(inputs, truth)
    keys = sorted(est)
    e = np.array([est[k][:3, 3] for k in keys])
    g = np.array([gt[k][:3, 3] for k in keys])

    def rmse(p):
        T = pose(p[1], p[2], p[0], p[3])
        return math.sqrt(np.mean(np.sum((e - (g @ T[:3, :3].T + T[:3, 3])) ** 2, axis=1)))

    best = minimize(rmse, x0=[0.0, 0.0, 0.0, 0.0], method="Nelder-Mead",
                    options={"xatol": 1e-9, "fatol": 1e-12, "maxiter": 40000, "maxfev": 40000})
    best = minimize(rmse, x0=best.x, method="Powell", options={"xtol": 1e-10, "ftol": 1e-14})
    assert report.ate_m == pytest.approx(best.fun, rel=1e-4)
    assert report.agents["a0"].ate_m < report.agents["a1"].ate_m  # the noise is on a1 only
    assert report.agents["a1"].keyframes == 60 and report.maps_joined


def test_ground_plane_umeyama_recovers_a_known_transform():
    rng = np.random.default_rng(1)
    src = np.column_stack([rng.uniform(-50, 50, 40), rng.uniform(-50, 50, 40), rng.normal(0, 0.1, 40)])
    T = pose(12.0, -7.0, 2.5, z=0.4)
    got = umeyama_ground_plane(src, src @ T[:3, :3].T + T[:3, 3])
    np.testing.assert_allclose(got, T, atol=1e-9)
    line = np.column_stack([np.arange(20.0), np.zeros(20), np.zeros(20)])  # a straight drive: still well posed
    np.testing.assert_allclose(umeyama_ground_plane(line, line @ T[:3, :3].T + T[:3, 3]), T, atol=1e-9)


def test_loop_edges_are_counted_and_judged_against_ground_truth(run):
    report = compute_report(*run[:2])
    assert (report.loops_inter, report.loops_intra, report.loops_wrong) == (1, 1, 1)


def test_static_objects_any_and_all_by_hand_count(run):
    report = compute_report(*run[:2])
    # ANY: reference {1,2,3,4}; predictions: 3 right + 1 false positive
    assert (report.static_any.count, report.static_any.reference) == (4, 4)
    assert report.static_any.precision == pytest.approx(3 / 4) and report.static_any.recall == pytest.approx(3 / 4)
    # precision counts a match with ANY real object: object 5 was not 'seen', a prediction on it is still right
    inputs, truth = run[:2]
    on_5 = StaticNode("tree", move_box(
        pose(300.0, -50.0, 0.7, z=2.0), truth.objects[4].box), frozenset({"a0"}))
    more = compute_report(dataclasses.replace(inputs, static_nodes=inputs.static_nodes + (on_5,)), truth)
    assert more.static_any.precision == pytest.approx(4 / 5) and more.static_any.recall == pytest.approx(3 / 4)
    assert 0.85 < report.static_any.miou < 1.0  # exact boxes, moved by the alignment fitted to noisy keyframes
    # ALL: reference {1,3}; predictions fused from both agents: nodes 0 and 2, both right
    assert (report.static_all.precision, report.static_all.recall) == (1.0, 1.0)


def test_intersections_paper_protocol(run):
    report = compute_report(*run[:2])
    # passed: the two corners (the far junction is never passed); both turned
    assert report.intersections_all.reference == 2 and report.intersections_turned.reference == 2
    # one prediction 3 m from corner a0 (and 40 m from corner a1: within 50 m too), one far off
    assert report.intersections_all.precision == pytest.approx(0.5)
    assert report.intersections_all.recall == pytest.approx(1.0)
    d = report.to_dict()
    assert d["intersections"]["missed_turned_xy"] == []
    assert d["dynamic_tracks"] == {"count": 3, "parked": 1, "moving": 2}
    assert d["events"]["merge"] == 2 and d["events"]["retransform"] == 0
    assert {k: d["loop_closures"][k] for k in ("intra", "inter", "wrong", "wrong_inter")} == \
        {"intra": 1, "inter": 1, "wrong": 1, "wrong_inter": 0}  # the wrong edge is the intra-agent one
    (bad,) = d["loop_closures"]["wrong_edges"]  # which edge, and how far off (it was built 2 m off)
    assert bad["target"] == ["a0", 5] and bad["source"] == ["a0", 40]
    assert bad["error_m"] == pytest.approx(2.0, abs=1e-3) and bad["error_deg"] == pytest.approx(0.0, abs=1e-3)


def test_intersections_strict_protocol_is_one_to_one_within_15_m(run):
    """The same run, strict: the prediction 3 m from corner a0 counts once, the 40 m neighbour not at all."""
    strict = compute_report(*run[:2]).intersections_strict
    assert (strict.count, strict.reference) == (2, 2)
    assert (strict.precision, strict.recall) == (pytest.approx(0.5), pytest.approx(0.5))
    assert strict.f1 == pytest.approx(0.5)
    assert compute_report(*run[:2]).to_dict()["intersections"]["strict"]["f1"] == pytest.approx(0.5)


def test_unjoined_maps_are_aligned_separately_and_reported():
    gt = {("a", i): pose(4.0 * i, 0.0, 0.0) for i in range(10)} | {("b", i): pose(0.0, 4.0 * i, math.pi / 2) for i in range(10)}
    est = {k: (pose(50, 0, 1.0) if k[0] == "a" else pose(-80, 20, -2.0)) @ T for k, T in gt.items()}
    inputs = ReportInputs(est, {"a": "m1", "b": "m2"}, (), (), np.zeros((0, 2)), (), {})
    truth = GroundTruth(gt, (), frozenset(), frozenset(), np.zeros((0, 2)), {})
    report = compute_report(inputs, truth)
    assert report.maps == 2 and not report.maps_joined and report.to_dict()["maps_joined"] is False
    assert report.ate_m == pytest.approx(0.0, abs=1e-9)  # each map is exact in its own frame


def test_objects_and_junctions_of_an_unjoined_map_are_scored_in_that_maps_frame():
    """Agent b's map is in another frame than a's (the larger one): b's object and junction, placed exactly in
    b's frame, must match; the same prediction claimed by agent a (whose frame differs) must not."""
    gt = {("a", i): pose(4.0 * i, 0.0, 0.0) for i in range(12)} | {("b", i): pose(0.0, 4.0 * i, math.pi / 2) for i in range(10)}
    T_a, T_b = pose(50, 0, 1.0), pose(-80, 20, -2.0)
    est = {k: (T_a if k[0] == "a" else T_b) @ T for k, T in gt.items()}
    obj = GtObject(1, "tree", GroundBox((3.0, 30.0, 1.0), (1.0, 1.0, 3.0), 0.0))
    in_b = GroundBox(tuple((T_b @ np.array([*obj.box.center, 1.0]))[:3]), obj.box.size, -2.0)
    corner = np.array([0.0, 0.0])
    j_b = (T_b @ np.array([*corner, 0.0, 1.0]))[:2]
    truth = GroundTruth(gt, (obj,), frozenset({1}), frozenset(), corner[None], {})
    scores = {}
    for owner in ("b", "a"):
        inputs = ReportInputs(est, {"a": "m1", "b": "m2"}, (), (StaticNode("tree", in_b, frozenset({owner})),),
                              j_b[None], (), {}, (frozenset({owner}),))
        scores[owner] = compute_report(inputs, truth, passed=np.array([0]), turned=np.array([0]))
    assert scores["b"].static_any.precision == 1.0 and scores["b"].static_any.recall == 1.0
    assert scores["b"].intersections_all.recall == 1.0
    # |T_a inv(T_b) p - p| is about 100 m here: far beyond both match radii
    assert scores["a"].static_any.precision == 0.0 and scores["a"].intersections_all.recall == 0.0


def test_turned_junctions_independent_of_sampling():
    straight = np.column_stack([np.linspace(-100, 100, 201), np.zeros(201)])
    turn = np.vstack([np.column_stack([np.linspace(-100, 0, 101), np.zeros(101)]),
                      np.column_stack([np.zeros(100), np.linspace(1, 100, 100)])])
    junctions = np.array([[0.0, 0.0], [50.0, 0.0], [0.0, 300.0]])
    passed, turned = turned_junctions(junctions, {"s": straight})
    assert list(passed) == [0, 1] and list(turned) == []
    passed, turned = turned_junctions(junctions, {"t": turn[::3]})
    assert list(passed) == [0] and list(turned) == [0]  # (50, 0) lies 50 m off the turning path


def test_merge_and_split_judgement_hand_cases():
    assert majority_instance([5, 5, 7]) == 5 and majority_instance([]) is None
    assert majority_instance([None, None, 3]) is None
    assert merge_is_right([[5, 5], [5, 7, 5]])  # both nodes mostly object 5
    assert not merge_is_right([[5, 5], [7]])  # two objects fused into one
    assert not merge_is_right([[None], [None]])  # false positives are never a right merge
    assert split_is_right([[5, 5], [7, 7]])
    assert not split_is_right([[5, 5], [5]])  # one object torn apart
    assert split_is_right([[5], [None]])  # a false positive separated from a real object


def test_judge_events_reads_members_around_the_event(store):
    from helpers import keyframe_record, observation_batch

    store.register_agent("a1")
    store.write_ingest([keyframe_record("a1", 0, np.random.default_rng(0))]
                       + [observation_batch("a1", 0, batch) for batch in range(3)])
    with store.read() as conn:  # 6 observations (a static and a dynamic one per batch); use five of them
        ids = [int(r[0]) for r in conn.exec_driver_sql("SELECT obs_id FROM observations ORDER BY obs_id").all()][:5]
    o = dict(zip(range(1, 6), ids))
    if True:
        with store.graph_revision("observation", "1") as g:
            a = g.create_node("static", "object", position=(0, 0, 0), label="tree", box=Box3((0, 0, 0), (1, 1, 3)))
            b = g.create_node("static", "object", position=(0.5, 0, 0), label="tree")
            c = g.create_node("static", "object", position=(9, 0, 0), label="tree")
            d = g.create_node("static", "object", position=(9.2, 0, 0), label="tree")
            for node, members in ((a, [1, 2]), (b, [3]), (c, [4]), (d, [5])):
                g.set_members(node, [o[m] for m in members])
        with store.graph_revision("pose_revision", "1", pose_revision=1) as g:
            g.merge_nodes(a, [b], label="tree")  # 1, 2, 3 are all object 10: right
            g.set_members(a, [o[1], o[2], o[3]])
            g.merge_nodes(c, [d], label="tree")  # 4 is object 11, 5 is object 12: wrong
            g.set_members(c, [o[4], o[5]])
        with store.graph_revision("pose_revision", "2", pose_revision=2) as g:
            parts = g.split_node(a, [{"position": (0, 0, 0)}, {"position": (3, 0, 0)}])  # 10 | 10: wrong
            g.set_members(parts[0], [o[1], o[2]])
            g.set_members(parts[1], [o[3]])
            parts = g.split_node(c, [{"position": (9, 0, 0)}, {"position": (9.2, 0, 0)}])  # 11 | 12: right
            g.set_members(parts[0], [o[4]])
            g.set_members(parts[1], [o[5]])
        judged = judge_events(store, {o[1]: 10, o[2]: 10, o[3]: 10, o[4]: 11, o[5]: 12})
    assert judged == {"merge": (1, 2), "split": (1, 2)}
