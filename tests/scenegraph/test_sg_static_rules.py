"""Issue 14: the rules that make static objects believable, each against an independent oracle:
evidence (confirmed / existence), the class vote, boxes from all observed points, association gates,
splits after a pose revision, and order independence of all of it (hypothesis)."""
from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from urbansg.core.records import Box3
from scenegraph.boxes import GroundBox, box_from_world_points, fuse_boxes, iou
from urbansg.core.scenegraph_config import FusionParams
from scenegraph.fusion import FusionState, StaticObservation


def pose(x=0.0, y=0.0, yaw=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = [x, y]
    return T


def box(x, y, z=1.0, size=(1.0, 1.0, 2.0), yaw=0.0) -> Box3:
    return Box3((x, y, z), size, (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))


def only(state: FusionState):
    (obj,) = state.objects.values()
    return obj


# --- evidence -------------------------------------------------------------------------------------------------
def test_an_object_is_confirmed_by_min_keyframes_keyframes_and_its_existence_is_the_noisy_or_of_keyframe_scores():
    scores = [0.5, 0.4, 0.7]
    state = FusionState(FusionParams(min_keyframes=3, min_existence=0.5))
    kf = {("a", k): pose() for k in range(3)}
    state.add_observations([StaticObservation(0, "tree", box(5, 0), ("a", 0), scores[0])], kf)
    assert not only(state).confirmed  # one keyframe: a candidate, kept
    # a second detection in the SAME keyframe is not independent evidence: still one keyframe, best score counts
    state.add_observations([StaticObservation(1, "tree", box(5.1, 0), ("a", 0), 0.9)])
    assert not only(state).confirmed and only(state).existence == 0.9
    state.add_observations([StaticObservation(2, "tree", box(5, 0.1), ("a", 1), scores[1])])
    assert not only(state).confirmed  # two keyframes
    state.add_observations([StaticObservation(3, "tree", box(4.9, 0), ("a", 2), scores[2])])
    obj = only(state)
    expected = 1 - (1 - 0.9) * (1 - 0.4) * (1 - 0.7)  # keyframe 0's best score is 0.9
    assert obj.confirmed and obj.n_keyframes == 3 and math.isclose(obj.existence, expected, abs_tol=1e-6)


def test_the_default_evidence_is_two_keyframes_and_existence_0_7():
    kf = {("a", k): pose() for k in range(2)}
    weak = FusionState()
    weak.add_observations([StaticObservation(k, "tree", box(5, 0), ("a", k), 0.4) for k in range(2)], kf)
    assert not only(weak).confirmed  # 1 - 0.6 ** 2 = 0.64 < 0.7
    strong = FusionState()
    strong.add_observations([StaticObservation(k, "tree", box(5, 0), ("a", k), s) for k, s in enumerate((0.5, 0.5))], kf)
    assert only(strong).confirmed  # 0.75 from two keyframes
    single = FusionState()
    single.add_observations([StaticObservation(0, "tree", box(5, 0), ("a", 0), 0.99)], kf)
    assert not only(single).confirmed  # one keyframe, however sure


def test_weak_evidence_stays_a_candidate_and_is_never_deleted():
    params = FusionParams(min_keyframes=2, min_existence=0.8)
    state = FusionState(params)
    state.add_observations([StaticObservation(k, "traffic sign", box(3, 0, size=(0.1, 0.7, 2.5)), ("a", k), 0.3)
                            for k in range(2)], {("a", k): pose() for k in range(2)})
    obj = only(state)
    assert not obj.confirmed and math.isclose(obj.existence, 1 - 0.7 ** 2, abs_tol=1e-6)  # 0.51 < 0.8
    assert len(state) == 1  # kept as a candidate


# --- class vote -------------------------------------------------------------------------------------------------
def test_the_class_is_the_score_weighted_vote_of_confusable_labels():
    state = FusionState(FusionParams(min_keyframes=1))
    light = (0.3, 0.3, 0.9)
    obs = [StaticObservation(0, "traffic light", box(4, 0, 4, light), ("a", 0), 0.6),
           StaticObservation(1, "traffic light", box(4, 0.02, 4, light), ("a", 1), 0.6),
           StaticObservation(2, "traffic sign", box(4.02, 0, 4, light), ("a", 2), 0.9)]
    state.add_observations(obs, {("a", k): pose() for k in range(3)})
    obj = only(state)  # one object, not one per label
    assert obj.label == "traffic light" and dict(obj.votes) == {"traffic light": 1.2, "traffic sign": 0.9}
    assert obj.confirmed


def test_an_object_voted_pole_is_kept_but_never_confirmed():
    state = FusionState()
    obs = [StaticObservation(k, "pole" if k else "traffic light", box(2, 0, 3, (0.2, 0.2, 6)), ("a", k), 0.8)
           for k in range(4)]
    state.add_observations(obs, {("a", k): pose() for k in range(4)})
    obj = only(state)
    assert obj.label == "pole" and not obj.confirmed and obj.n_keyframes == 4


def test_a_tree_and_a_sign_beside_it_do_not_join():
    state = FusionState(FusionParams(min_keyframes=1))
    state.add_observations([StaticObservation(0, "tree", box(0, 0, 2, (3, 3, 4)), "k"),
                            StaticObservation(1, "traffic sign", box(1.52, 0, 2, (0.1, 0.7, 2.5)), "k")],
                           {"k": pose()})
    # 30 % of the sign's box lies in the crown's box: below cross_class_overlap (0.5), separate objects
    assert len(state) == 2
    # a confused label INSIDE the crown (the detector called part of the tree a sign) joins it, and the vote says tree
    state.add_observations([StaticObservation(2, "traffic sign", box(0.3, 0, 2, (1.0, 1.0, 1.0)), "k", 0.5)])
    assert {(o.members, o.label) for o in state.objects.values()} == {(frozenset({0, 2}), "tree"),
                                                                     (frozenset({1}), "traffic sign")}


# --- association --------------------------------------------------------------------------------------------
def test_thin_partial_views_within_the_class_distance_join_and_farther_ones_do_not():
    sign = (0.1, 0.7, 2.5)
    state = FusionState(FusionParams(min_keyframes=1))
    # 0.3 m apart across their thin axis: the boxes do not overlap, the centres are within 1.0 m; 1.2 m is too far
    state.add_observations([StaticObservation(0, "traffic sign", box(5.0, 0, size=sign), "k0"),
                            StaticObservation(1, "traffic sign", box(5.3, 0, size=sign), "k1"),
                            StaticObservation(2, "traffic sign", box(6.5, 0, size=sign), "k2")],
                           {"k0": pose(), "k1": pose(), "k2": pose()})
    assert {o.members for o in state.objects.values()} == {frozenset({0, 1}), frozenset({2})}


def test_two_agents_views_of_one_pole_stay_one_object_across_a_revision_that_moves_one_by_most_of_a_metre():
    # measured: after a join, two agents' views of one pole lie 0.3-0.8 m apart (docs/SCENEGRAPH.md)
    pole = (0.1, 0.1, 4.0)
    state = FusionState(FusionParams(min_keyframes=1))
    state.add_observations([StaticObservation(0, "pole", box(3.0, 0, size=pole), ("a", 0)),
                            StaticObservation(1, "pole", box(3.1, 0, size=pole), ("b", 0))],
                           {("a", 0): pose(), ("b", 0): pose()})
    diff = state.apply_poses({("b", 0): pose(0.0, 1.2)})  # 1.2 m off: still within the pole's 1.5 m
    assert len(state) == 1 and not [e for e in diff.events if e.kind == "split"]
    diff = state.apply_poses({("b", 0): pose(0.0, 1.7)})
    assert len(state) == 2 and [e.kind for e in diff.events].count("split") == 1


def test_partial_views_of_one_crown_within_the_link_gap_stay_linked_and_a_wider_gap_splits():
    # two halves of one crown (3 x 1.5 m each, centres 1.6 m apart: beyond the tree's 1.0 m centre distance); the
    # gap rule is off by default (it merged neighbouring Oxford trees), on here
    half = (3.0, 1.5, 4.0)
    state = FusionState(FusionParams(min_keyframes=1, link_gap_m=(("tree", 0.5),)))
    state.add_observations([StaticObservation(0, "tree", box(0, 0, 2, half), ("a", 0)),
                            StaticObservation(1, "tree", box(0, 1.6, 2, half), ("b", 0))],
                           {("a", 0): pose(), ("b", 0): pose()})
    assert len(state) == 1  # they overlap by 0.1 m
    state.apply_poses({("b", 0): pose(0.0, 0.3)})  # now 0.2 m apart: within the 0.5 m gap
    assert len(state) == 1
    state.apply_poses({("b", 0): pose(0.0, 0.7)})  # 0.6 m apart
    assert len(state) == 2
    state.apply_poses({("b", 0): pose(0.0, 0.3)})  # back within the gap: one object again
    assert len(state) == 1
    no_gap = FusionState(FusionParams(min_keyframes=1))  # the same 0.2 m without the gap rule (the default)
    no_gap.add_observations([StaticObservation(0, "tree", box(0, 0, 2, half), ("a", 0)),
                             StaticObservation(1, "tree", box(0, 1.9, 2, half), ("b", 0))],
                            {("a", 0): pose(), ("b", 0): pose()})
    assert len(no_gap) == 2


def test_the_distance_gate_is_found_across_grid_cells():
    # centres 0.4 m apart on both sides of a grid-cell border (8 m): the candidate search must still find them
    state = FusionState(FusionParams(min_keyframes=1))
    tiny = (0.05, 0.05, 1.0)
    state.add_observations([StaticObservation(0, "traffic light", box(7.8, 0, size=tiny), "k"),
                            StaticObservation(1, "traffic light", box(8.2, 0, size=tiny), "k")], {"k": pose()})
    assert len(state) == 1


# --- boxes from all observed points ---------------------------------------------------------------------------
def _surface_points(true: GroundBox, side: int, n: int, rng, t_range=(-1.0, 1.0)) -> np.ndarray:
    """Points on one vertical face (side 0..3) of a yaw box; ``t_range``: the part of the face (-1..1)."""
    hl, hw, h = true.size[0] / 2, true.size[1] / 2, true.size[2]
    t = rng.uniform(*t_range, n)
    z = rng.uniform(true.center[2] - h / 2, true.center[2] + h / 2, n)
    u, v = [(np.full(n, hl), t * hw), (t * hl, np.full(n, hw)), (np.full(n, -hl), t * hw), (t * hl, np.full(n, -hw))][side]
    c, s = math.cos(true.yaw), math.sin(true.yaw)
    return np.column_stack([true.center[0] + c * u - s * v, true.center[1] + s * u + c * v, z])


def test_the_box_of_all_points_recovers_an_object_seen_from_several_sides():
    rng = np.random.default_rng(4)
    true = GroundBox((20.0, -3.0, 3.6), (4.0, 3.0, 7.2), 0.4)
    # each view: the halves of two adjacent faces around one corner (an L, as a LiDAR sees a corner)
    pos, neg = (-0.4, 1.0), (-1.0, 0.4)  # each view sees 70 % of two faces: neighbouring views overlap
    corners = [((0, pos), (1, pos)), ((1, neg), (2, pos)), ((2, neg), (3, neg)), ((3, pos), (0, neg))]
    views = [np.concatenate([_surface_points(true, face, 150, rng, half) for face, half in corner]) for corner in corners]
    obs, poses = [], {}
    for k, pts in enumerate(views):
        T = pose(5.0 * k, -2.0, 0.3 * k)  # each view in its own keyframe frame
        local = (pts - T[:3, 3]) @ T[:3, :3]
        lo, hi = local.min(axis=0), local.max(axis=0)
        obs.append(StaticObservation(k, "tree", Box3(tuple((lo + hi) / 2), tuple(hi - lo)), ("a", k), 0.8, local))
        poses[("a", k)] = T
    state = FusionState()
    state.add_observations(obs, poses)
    obj = only(state)
    assert iou(obj.box, true) > 0.9
    partial = fuse_boxes([state.world_box(k) for k in range(4)])  # the old rule: median of the partial boxes
    assert iou(partial, true) < 0.6


def test_box_from_points_is_exact_for_a_box_shell_and_independent_of_order():
    rng = np.random.default_rng(1)
    true = GroundBox((1.0, 2.0, 0.5), (2.0, 0.5, 1.0), 1.1)
    pts = np.concatenate([_surface_points(true, s, 200, rng) for s in range(4)])
    pts = np.concatenate([pts, np.array([(x, y, z) for x, y in true.corners for z in true.z_range()])])
    a = box_from_world_points(pts)
    b = box_from_world_points(pts[rng.permutation(len(pts))])
    assert a == b and iou(a, true) > 0.999


# --- splits ---------------------------------------------------------------------------------------------------
def test_a_pose_revision_that_moves_a_drifted_keyframe_off_a_wrongly_merged_object_splits_it():
    state = FusionState()
    a = [StaticObservation(k, "tree", box(10, 2, 2, (3, 3, 4)), ("a", k), 0.7) for k in range(3)]
    b = [StaticObservation(10 + k, "tree", box(10, 2, 2, (3, 3, 4)), ("b", k), 0.7) for k in range(3)]
    drifted = {("b", k): pose() for k in range(3)}  # b truly stands 8 m further: its tree is another tree
    state.add_observations(a + b, {**{("a", k): pose() for k in range(3)}, **drifted})
    (merged,) = state.objects
    diff = state.apply_poses({("b", k): pose(8.0, 0.0) for k in range(3)})
    assert [e.kind for e in diff.events] == ["split"] and diff.events[0].object_id == merged
    assert {o.members for o in state.objects.values()} == {frozenset(range(3)), frozenset(range(10, 13))}
    assert all(o.confirmed for o in state.objects.values())


# --- order independence (property) ----------------------------------------------------------------------------
LABELS = ("tree", "traffic sign", "traffic light", "pole")


def _scene(seed: int, n_objects: int, per_object: int):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-20, 20, (n_objects, 2))
    obs, poses = [], {}
    for k in range(n_objects * per_object):
        i = k % n_objects
        key = ("agent", k % 5)
        T = poses.setdefault(key, pose(*rng.uniform(-30, 30, 2), rng.uniform(-3, 3)))
        c = centres[i] + rng.normal(0, 0.3, 2)
        local = np.linalg.inv(T) @ np.array([c[0], c[1], 1.0, 1.0])
        label = LABELS[i % 2] if rng.random() > 0.3 else LABELS[int(rng.integers(4))]
        size = tuple(rng.uniform(0.3, 1.6, 3))
        pts = local[:3] + rng.uniform(-0.5, 0.5, (int(rng.integers(3, 30)), 3)) * size if rng.random() < 0.7 else None
        obs.append(StaticObservation(k, label, box(local[0], local[1], size=size, yaw=float(rng.uniform(-3, 3))),
                                     key, float(rng.uniform(0.2, 0.95)), pts))
    return obs, poses


def _snapshot(state: FusionState) -> set:
    return {(o.members, o.label, o.confirmed, o.existence, o.votes,
             tuple(round(v, 9) for v in (*o.box.center, *o.box.size, math.sin(2 * o.box.yaw))))
            for o in state.objects.values()}


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 10), st.integers(1, 5), st.randoms(use_true_random=False),
       st.integers(1, 4))
def test_objects_labels_evidence_and_point_boxes_do_not_depend_on_order(seed, n_objects, per_object, rnd, n_batches):
    obs, poses = _scene(seed, n_objects, per_object)
    reference = FusionState()
    reference.add_observations(obs, poses)
    shuffled = list(obs)
    rnd.shuffle(shuffled)
    cuts = sorted(rnd.randrange(len(shuffled) + 1) for _ in range(n_batches - 1))
    state = FusionState()
    for lo, hi in zip([0, *cuts], [*cuts, len(shuffled)]):
        state.add_observations(shuffled[lo:hi], {o.keyframe: poses[o.keyframe] for o in shuffled[lo:hi]})
    assert _snapshot(state) == _snapshot(reference)


def test_rectangle_heading_is_the_mean_modulo_90_degrees():
    from scenegraph.boxes import rectangle_heading

    boxes = [GroundBox((0, 0, 0), (1, 2, 1), y) for y in (0.1, 0.1 + math.pi / 2, 0.1 - math.pi, 0.12, 0.08)]
    assert math.isclose(rectangle_heading(boxes), 0.1, abs_tol=1e-9)
    assert rectangle_heading(boxes) == rectangle_heading(boxes[::-1])


def test_a_wall_long_fused_footprint_is_not_confirmed_as_a_tree():
    # three keyframes see a 12 m long, thin patch labelled tree (a wall behind a false box): kept, not believed
    state = FusionState()
    state.add_observations([StaticObservation(k, "tree", box(10, 0, 2, (0.2, 12.0, 4.0)), ("a", k), 0.9)
                            for k in range(3)], {("a", k): pose() for k in range(3)})
    obj = only(state)
    assert obj.n_keyframes == 3 and obj.existence > 0.99 and not obj.confirmed


def test_a_thin_patch_of_wall_labelled_tree_is_not_confirmed_but_a_partly_seen_crown_is():
    """``min_footprint_m``: a crown's footprint is never 0.1 m deep; the points of a wall patch are (docs/RESULTS.md,
    "Negative evidence")."""
    for depth, believed in ((0.1, False), (0.5, True)):
        state = FusionState()
        state.add_observations([StaticObservation(k, "tree", box(10, 0, 2, (depth, 3.0, 4.0)), ("a", k), 0.9)
                                for k in range(3)], {("a", k): pose() for k in range(3)})
        assert only(state).confirmed is believed
