"""evaluation/report.py on hand-built runs, against independent oracles (scipy optimisation, hand counts)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import minimize

from urbansg.evaluation.groundtruth import GroundTruth, GtActor, GtObject, turned_junctions
from urbansg.core.records import LoopEdge
from urbansg.evaluation.report import (ReportInputs, StaticNode, TrackNode, compute_report, judge_events,
                               majority_instance, move_box, merge_is_right, read_inputs, split_is_right)
from urbansg.core.records import Box3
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
    right = LoopEdge.between(("a0", 10), ("a1", 20), np.linalg.inv(gt[("a0", 10)]) @ gt[("a1", 20)])
    wrong = LoopEdge.between(("a0", 5), ("a0", 40), np.linalg.inv(gt[("a0", 5)]) @ gt[("a0", 40)] @ pose(2.0, 0.0, 0.0))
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
    assert {k: d["dynamic_tracks"][k] for k in ("count", "parked", "moving")} == {"count": 3, "parked": 1, "moving": 2}
    assert d["dynamic_tracks"]["following"] is None  # no actors in this ground truth: tracks not scored
    assert (d["dynamic_tracks"]["scored"], d["dynamic_tracks"]["unscored"]) == (0, 3)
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


def test_turned_junctions_on_a_later_visit():
    """A drive that starts at a junction going straight and comes back later to turn there has turned there;
    one that only passes it straight twice has not."""
    leg = lambda a, b, n: np.column_stack([np.linspace(a[0], b[0], n), np.linspace(a[1], b[1], n)])
    ring = [(0, 0), (0, 100), (100, 100), (100, 0), (0, 0)]  # a square block, back to its start corner
    back_and_turn = np.vstack([leg(ring[i], ring[i + 1], 101)[1 if i else 0:] for i in range(4)]
                              + [leg((0, 0), (0, -100), 101)[1:]])  # ... arrives westward, leaves south
    back_straight = np.vstack([leg(ring[i], ring[i + 1], 101)[1 if i else 0:] for i in range(4)]
                              + [leg((0, 0), (-100, 0), 101)[1:]])  # ... arrives and leaves westward
    junctions = np.array([[0.0, 0.0]])
    assert list(turned_junctions(junctions, {"t": back_and_turn})[1]) == [0]
    assert list(turned_junctions(junctions, {"s": back_straight})[1]) == []
    assert list(turned_junctions(junctions, {"s": back_straight})[0]) == [0]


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


# -- dynamic tracks (issue 14 item 5) -------------------------------------------------------------
PARKED_XY = (20.0, 5.0)  # actor 7: a parked car
OFFSET_S = 1000.0  # store stamps = simulator stamps + this


def moving_xy(t):  # actor 8: a car at 10 m/s along y = -3 (x = 10 t)
    t = np.asarray(t, float)
    return np.column_stack([10.0 * t, np.full(len(t), -3.0)])


ACTORS = (GtActor(7, "parked_car", True, lambda t: np.broadcast_to(PARKED_XY, (len(t), 2))),
          GtActor(8, "car", False, moving_xy))


def track(agent, parked, stamps, xy, T_est_gt=pose(300.0, -50.0, 0.7, z=2.0)):
    """A track node from ground-truth positions (sim time): stored in the estimate's frame, at store stamps."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    gt_xyz = np.column_stack([xy, np.full(len(xy), 0.5)])
    return TrackNode(parked, agent, np.asarray(stamps, float) + OFFSET_S, gt_xyz @ T_est_gt[:3, :3].T + T_est_gt[:3, 3])


def hand_tracks():
    ring = [(0.4 * math.cos(a), 0.4 * math.sin(a)) for a in np.linspace(0, 2 * math.pi, 5, endpoint=False)]
    t_b, t_c = np.arange(0.0, 2.01, 0.5), np.arange(3.0, 4.01, 0.25)
    return (
        track("a0", True, np.arange(5.0), [(PARKED_XY[0] + dx, PARKED_XY[1] + dy) for dx, dy in ring]),  # A: actor 7, 0.4 m
        track("a0", False, t_b, moving_xy(t_b) + [0.0, 1.0]),  # B: actor 8, 1 m beside it, 20 m in 2 s: moving (right)
        track("a0", True, t_c, moving_xy(t_c) + [0.5, 0.0]),  # C: a fragment of 8 (3-4 s: 10 m), called parked (wrong)
        track("a1", True, np.arange(3.0), [(100.0, 100.0)] * 3),  # D: near no actor: false
    )


def with_tracks(run, tracks, stamps=True):
    inputs, truth = run[:2]
    sim_stamps = {k: 0.1 * k[1] for k in truth.T_world_keyframe}
    inputs = dataclasses.replace(inputs, tracks=tuple(t.parked for t in tracks), dynamic_tracks=tuple(tracks),
                                 keyframe_stamps={k: t + OFFSET_S for k, t in sim_stamps.items()} if stamps else {})
    return inputs, dataclasses.replace(truth, actors=ACTORS, keyframe_stamps=sim_stamps if stamps else {})


def test_dynamic_tracks_against_a_parked_and_a_moving_actor_by_hand_count(run):
    report = compute_report(*with_tracks(run, hand_tracks()))
    s = report.track_scores
    assert s.followed == (7, 8, 8, None)
    d = report.to_dict()["dynamic_tracks"]
    assert (d["count"], d["parked"], d["moving"], d["scored"], d["unscored"]) == (4, 3, 1, 4, 0)
    assert (d["following"], d["false"], d["following_fraction"]) == (3, 1, 0.75)  # A, B, C follow; D is false
    assert (d["actors_followed"], d["tracks_per_actor"], d["fragmented_actors"]) == (2, 1.5, 1)  # 8 has B and C
    assert d["per_agent"] == {"pairs": 2, "tracks_per_actor": 1.5, "fragmented": 1}  # (7, a0): A; (8, a0): B, C
    # ground truth over each track's span: 7 stands (A parked: right); 8 moves 20 m (B moving: right) and 10 m (C
    # parked: wrong)
    assert d["state_confusion"] == {"parked": {"parked": 1, "moving": 0}, "moving": {"parked": 1, "moving": 1}}
    assert d["state_accuracy"] == pytest.approx(2 / 3, abs=1e-4)
    assert d["actors_followed_by_kind"] == {"car": 1, "parked_car": 1}
    assert d["median_distance_m"] == pytest.approx(0.5, abs=0.1)  # medians 0.4, 1.0, 0.5 (alignment to noisy keyframes)


def test_dynamic_tracks_fragmentation_per_agent_unplaced_and_time_offset(run):
    e = track("a1", True, [1.0, 2.0, 3.0], [PARKED_XY] * 3)  # E: the parked car seen by the other agent too
    f = track("zz", False, [0.0, 1.0], [PARKED_XY] * 2)  # F: an agent without keyframes: no map, not scored
    d = compute_report(*with_tracks(run, hand_tracks() + (e, f))).to_dict()["dynamic_tracks"]
    assert (d["count"], d["scored"], d["unscored"], d["following"], d["false"]) == (6, 5, 1, 4, 1)
    assert (d["actors_followed"], d["tracks_per_actor"], d["fragmented_actors"]) == (2, 2.0, 2)  # 7: A, E; 8: B, C
    # per agent, 7 is one track for a0 and one for a1: only (8, a0) is fragmented
    assert d["per_agent"] == {"pairs": 3, "tracks_per_actor": pytest.approx(4 / 3, abs=1e-4), "fragmented": 1}
    assert d["state_accuracy"] == 0.75
    # without the keyframe stamps the store stamps are taken as simulator time: 8 is 10 km away, B and C are false
    late = compute_report(*with_tracks(run, hand_tracks(), stamps=False)).track_scores
    assert late.followed == (7, None, None, None)


def test_dynamic_tracks_unscored_without_actors_or_observations(run):
    inputs, truth = with_tracks(run, hand_tracks())
    d = compute_report(inputs, dataclasses.replace(truth, actors=())).to_dict()["dynamic_tracks"]
    assert d["count"] == 4 and d["following"] is None and d["unscored"] == 4
    empty = dataclasses.replace(hand_tracks()[0], stamps=np.zeros(0), positions=np.zeros((0, 3)))
    d = compute_report(*with_tracks(run, (empty,) + hand_tracks()[1:])).to_dict()["dynamic_tracks"]
    assert (d["scored"], d["unscored"], d["following"]) == (3, 1, 2)


def test_read_inputs_places_each_track_observation_through_its_keyframe_pose(store):
    """The builder's track nodes read back with their members: world position = latest keyframe pose @ the
    observation (keyframe frame), the observation's own stamp, the node's agent and state."""
    import hashlib

    from urbansg.core.records import AgentTransformRecord, DynamicObservationRecord, KeyframePoseRecord, \
        KeyframeRecord, ObservationBatchRecord
    from scenegraph.builder import SceneGraphBuilder

    store.register_agent("a1")
    scan = np.zeros((4, 4), dtype="<f4").tobytes()
    poses = {("a1", s): pose(2.0 * s, 0.0, 0.3) for s in range(6)}
    items = [KeyframeRecord("a1", s, 1.7e9 + s, np.eye(4), 4, scan, None, hashlib.sha256(f"k{s}".encode()).hexdigest())
             for s in range(6)]
    world = {s: (10.0, 4.0, 0.0) for s in range(6)}  # a parked car at (10, 4)
    for s in range(6):
        T = np.linalg.inv(poses[("a1", s)])
        local = tuple(T[:3, :3] @ np.array(world[s]) + T[:3, 3])
        obs = DynamicObservationRecord(1, "cam0", "car", 0.9, local, None, 1.7e9 + s + 0.05)
        items.append(ObservationBatchRecord("a1", s, 0, (), (obs,), hashlib.sha256(f"b{s}".encode()).hexdigest()))
    assert all(o.status.value == "stored" for o in store.write_ingest(items))
    store.write_pose_revision("test", [AgentTransformRecord("a1", "map-a1", np.eye(4))],
                              [KeyframePoseRecord(a, s, T) for (a, s), T in sorted(poses.items())])
    SceneGraphBuilder(store).step()
    inputs = read_inputs(store)
    (t,) = inputs.dynamic_tracks
    assert inputs.tracks == (True,) and t.parked and t.agent == "a1"
    np.testing.assert_allclose(t.stamps, 1.7e9 + np.arange(6) + 0.05)
    np.testing.assert_allclose(t.positions, [world[s] for s in range(6)], atol=1e-9)
    assert inputs.keyframe_stamps[("a1", 3)] == 1.7e9 + 3


def test_ground_truth_road_users_are_where_the_simulator_renders_them():
    """GtActor positions against the ray caster's own vectorised actor table (sim.raycast.ActorTable, another
    implementation of the same motion) and the parked cars' boxes."""
    from urbansg.sources.spec import build_simulation
    from urbansg.evaluation.groundtruth import road_users

    sim = build_simulation("sim:procedural?blocks=2&seed=14&agents=1&frames=20", cameras=0)
    users = road_users(sim.world)
    moving = [u for u in users if not u.parked]
    parked = [u for u in users if u.parked]
    assert len(moving) == len(sim.world.actors) > 0
    assert {u.id for u in parked} == {o.id for o in sim.world.objects if o.kind == "parked_car"}
    for t in (0.0, 3.7, 41.0):
        xy, _ = sim.caster.actors.states(t)
        np.testing.assert_allclose([u.xy([t])[0] for u in moving], xy, atol=1e-6)
    car = next(o for o in sim.world.objects if o.kind == "parked_car")
    got = next(u for u in parked if u.id == car.id).xy([0.0, 100.0])
    np.testing.assert_allclose(got, [car.center[:2]] * 2)


def test_dynamic_track_scores_are_the_same_across_chunks():
    """More observations than one chunk (4000): the moving actor is evaluated at every track's own stamps."""
    from scenegraph.evaluate import TrackToScore, _chunks, dynamic_track_scores

    assert _chunks([3, 3, 3], 5) == [(0, 1), (1, 2), (2, 3)] and _chunks([1, 1, 5, 1], 3) == [(0, 2), (2, 3), (3, 4)]
    assert _chunks([9], 3) == [(0, 1)] and _chunks([], 3) == []
    rng = np.random.default_rng(3)
    tracks = []
    for k in range(1500):  # 3 observations each at random times: 4500 observations
        t = np.sort(rng.uniform(0, 100, 3))
        tracks.append(TrackToScore(False, "a", t, moving_xy(t) + [0.0, 0.5]) if k % 2 else
                      TrackToScore(True, "a", t, np.array([PARKED_XY] * 3)))
    s = dynamic_track_scores(tracks, ACTORS)
    assert s.followed == tuple(8 if k % 2 else 7 for k in range(1500))
    assert s.median_distance_m == pytest.approx(0.25)  # 0.5 for the moving ones, 0 for the parked ones


def test_instances_from_points_by_hand():
    """Points through the keyframe's GT pose; the object whose (grown) box holds most of them, if at least half."""
    from urbansg.evaluation.groundtruth import GtObject
    from urbansg.evaluation.report import instances_from_points

    yaw = np.radians(30.0)
    pole = GtObject(7, "pole", GroundBox((10.0, 0.0, 2.0), (0.3, 0.3, 4.0), 0.0))
    sign = GtObject(8, "traffic_sign", GroundBox((14.0, 0.0, 2.0), (2.0, 0.2, 1.0), yaw))
    T = np.eye(4)
    T[:3, 3] = [5.0, 0.0, 0.0]  # keyframe 5 m along x: world = local + (5, 0, 0)
    along = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    on_sign = np.array([9.0, 0.0, 2.0]) + np.outer(np.linspace(-0.9, 0.9, 10), along)  # inside only when rotated
    points = {
        1: np.array([[5.0, 0.0, 1.0], [5.05, 0.05, 3.0], [5.1, -0.1, 0.5]]),  # on the pole
        2: on_sign,
        3: np.array([[5.0, 0.0, 1.0], [20.0, 5.0, 1.0], [21.0, 5.0, 1.0]]),  # one of three on the pole: nobody's
        4: np.array([[5.0, 0.0, 1.0]]),  # keyframe without a GT pose
    }
    keyframe = {1: ("a", 0), 2: ("a", 0), 3: ("a", 0), 4: ("a", 9)}
    got = instances_from_points(points, keyframe, {("a", 0): T}, [pole, sign])
    assert got == {1: 7, 2: 8, 3: None, 4: None}
