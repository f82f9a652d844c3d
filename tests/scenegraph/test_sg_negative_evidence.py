"""Negative evidence (issue 14): an object is believed only when its keyframes are at least ``min_detection_ratio``
of the keyframes that could have seen it (``scenegraph.looks``). Hand cases, and a brute-force oracle over every
keyframe for random drives, observations in any order and pose revisions (hypothesis)."""
from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from urbansg.core.records import Box3
from urbansg.core.scenegraph_config import FusionParams
from scenegraph.fusion import FusionState, StaticObservation


def pose(x=0.0, y=0.0, yaw=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = [x, y]
    return T


def box(x, y, size=(1.0, 1.0, 2.0)) -> Box3:
    return Box3((x, y, 1.0), size, (1.0, 0.0, 0.0, 0.0))


def seen_from(T: np.ndarray, world_xy) -> Box3:
    """The box of a world point as keyframe ``T`` would report it (keyframe frame)."""
    local = np.linalg.inv(T) @ np.array([world_xy[0], world_xy[1], 1.0, 1.0])
    return box(local[0], local[1])


def only(state: FusionState):
    (obj,) = state.objects.values()
    return obj


def drive_east(n: int, step: float = 2.0, y: float = 0.0) -> dict:
    return {("a", k): pose(k * step, y) for k in range(n)}


def all_round(key, first_id: int = 1000, sectors: int = 24) -> list[StaticObservation]:
    """Poles 40 m away at the middle of every bearing sector of one keyframe: cameras that look all round."""
    return [StaticObservation(first_id + s, "pole", box(40 * math.cos(a), 40 * math.sin(a)), key)
            for s, a in enumerate(-math.pi + (np.arange(sectors) + 0.5) * 2 * math.pi / sectors)]


def test_a_tree_seen_by_two_of_ten_keyframes_that_pass_it_is_kept_but_not_believed():
    poses = drive_east(10)  # x = 0 .. 18, the tree at (9, 4): every keyframe within 15 m
    state = FusionState()
    state.set_poses(poses)
    state.add_observations(all_round(("a", 0)))
    diff = state.add_observations([StaticObservation(i, "tree", seen_from(poses[("a", k)], (9, 4)), ("a", k), 0.9)
                                   for i, k in enumerate((3, 4))])
    tree = next(o for o in diff.objects.values() if o.label == "tree")
    assert tree.n_keyframes == 2 and not tree.confirmed  # 2 of 10 < 0.3
    diff = state.add_observations([StaticObservation(10, "tree", seen_from(poses[("a", 5)], (9, 4)), ("a", 5), 0.9)])
    tree = next(o for o in state.objects.values() if o.label == "tree")
    assert tree.confirmed  # 3 of 10 = 0.3
    assert [e.kind for e in diff.events] == ["update"]
    off = FusionState(FusionParams(min_detection_ratio=0.0))
    off.add_observations([StaticObservation(i, "tree", seen_from(poses[("a", k)], (9, 4)), ("a", k), 0.9)
                          for i, k in enumerate((3, 4))], poses)
    assert only(off).confirmed  # the rule off: two keyframes suffice, as before


def test_keyframes_that_arrive_later_and_miss_the_object_withdraw_belief():
    poses = drive_east(4)
    state = FusionState()
    state.add_observations(all_round(("a", 0)), poses)
    state.add_observations([StaticObservation(k, "tree", seen_from(poses[("a", k)], (3, 4)), ("a", k), 0.9)
                            for k in range(2)])
    assert next(o for o in state.objects.values() if o.label == "tree").confirmed  # 2 of 4 keyframes
    more = {("a", k): pose(k * 2.0) for k in range(4, 8)}
    diff = state.apply_poses(more)  # first poses of four keyframes that saw nothing there
    tree = next(o for o in state.objects.values() if o.label == "tree")
    assert not tree.confirmed and [e.kind for e in diff.events] == ["update"]  # 2 of 8


def test_a_forward_camera_passing_an_object_does_not_count_the_keyframes_that_left_it_behind():
    """Only sectors where the agent has ever detected something count: a car with one forward camera has
    passed a sign; the eight keyframes beyond it see it behind them."""
    poses = drive_east(12)  # x = 0 .. 22; the sign at (6, 2): keyframes 4..11 have it behind or beside them
    state = FusionState()
    ahead = [StaticObservation(i, "traffic sign", seen_from(poses[("a", k)], (6, 2)), ("a", k), 0.9)
             for i, k in enumerate((0, 1))]
    state.add_observations(ahead, poses)
    assert only(state).confirmed  # 2 of the 4 keyframes that had it ahead (sectors 12-13 of 24: the camera's)
    surround = FusionState()
    surround.add_observations(all_round(("a", 0)), poses)
    surround.add_observations(ahead)
    sign = next(o for o in surround.objects.values() if o.label == "traffic sign")
    assert not sign.confirmed  # cameras all round: every keyframe within 15 m counts, 2 of 11


def test_a_sector_covered_later_withdraws_belief_from_objects_it_did_not_touch():
    """Coverage is learnt: once the agent is seen to detect behind itself, the keyframes that had the tree behind
    them count, although the new observation is nowhere near the tree."""
    poses = drive_east(8)
    state = FusionState()
    state.add_observations([StaticObservation(k, "tree", seen_from(poses[("a", k)], (3, 4)), ("a", k), 0.9)
                            for k in range(2)], poses)
    assert only(state).confirmed  # only the two sectors it was seen in are known to be covered
    diff = state.add_observations(all_round(("a", 7)))
    tree = next(o for o in state.objects.values() if o.label == "tree")
    assert not tree.confirmed and tree.object_id in diff.objects  # 2 of 8: an update, with the poles' creation


def test_an_object_seen_only_from_afar_counts_the_nearer_keyframes_that_missed_it():
    """A keyframe nearer than the nearest one that saw the object could have seen it too: a "tree" that two
    keyframes report 40 m ahead, and the eight keyframes that then drive to 20 m of it do not."""
    poses = drive_east(10, step=2.0)  # x = 0 .. 18; the "tree" at (58, 0): 40 m from keyframe 9
    state = FusionState()
    state.add_observations(all_round(("a", 0)), poses)
    far = [StaticObservation(i, "tree", seen_from(poses[("a", k)], (58, 0)), ("a", k), 0.9) for i, k in enumerate((0, 1))]
    diff = state.add_observations(far)
    tree = next(o for o in diff.objects.values() if o.label == "tree")
    assert not tree.confirmed  # 2 of 10 within 56 m (the nearest keyframe that saw it)
    near = FusionState(FusionParams(look_distance_m=15.0))
    near.add_observations(all_round(("a", 0)), poses)
    near.add_observations([StaticObservation(i, "tree", seen_from(poses[("a", k)], (58, 0)), ("a", k), 0.9)
                           for i, k in enumerate((8, 9))])
    assert next(o for o in near.objects.values() if o.label == "tree").confirmed  # seen from 40 and 42 m: 2 of 2


def test_keyframes_that_move_into_a_far_seen_objects_look_disc_withdraw_belief():
    poses = drive_east(10, step=2.0)
    away = {k: pose(T[0, 3], 500.0) for k, T in poses.items() if k[1] >= 2}
    state = FusionState()
    state.add_observations(all_round(("a", 0)), {**poses, **away})
    state.add_observations([StaticObservation(i, "tree", seen_from(poses[("a", k)], (58, 0)), ("a", k), 0.9)
                            for i, k in enumerate((0, 1))])
    assert next(o for o in state.objects.values() if o.label == "tree").confirmed  # no other keyframe near it
    diff = state.apply_poses({k: poses[k] for k in away})  # now 40-56 m from it, nearer than the keyframes that saw it
    tree = next(o for o in state.objects.values() if o.label == "tree")
    assert not tree.confirmed and tree.object_id in diff.objects


def test_keyframes_of_another_map_never_count():
    poses = drive_east(8)
    state = FusionState()
    state.assign_maps({k: ("m1" if k[1] < 2 else "m2") for k in poses})
    state.add_observations([StaticObservation(k, "tree", seen_from(poses[("a", k)], (1, 3)), ("a", k), 0.9)
                            for k in range(2)], poses)
    assert only(state).confirmed  # the six keyframes of map m2 lie at the same numbers, in another frame


# --- oracle: every keyframe, every sector, from scratch ---------------------------------------------------------
def oracle_ratio(obj, poses: dict, observations: list, params: FusionParams) -> float:
    sectors = {}
    for ob in observations:
        sectors.setdefault(ob.keyframe[0], set()).add(
            int((math.atan2(ob.box.center[1], ob.box.center[0]) + math.pi) // (2 * math.pi / params.bearing_sectors))
            % params.bearing_sectors)
    mine = {next(o for o in observations if o.obs_id == m).keyframe for m in obj.members}
    c = np.array(obj.box.center)
    radius = max(params.look_distance_m, min(math.hypot(*(c - poses[k][:3, 3])[:2]) for k in mine))
    looks = set(mine)
    for key, T in poses.items():
        d = c - T[:3, 3]
        if math.hypot(d[0], d[1]) > radius:
            continue
        local = T[:3, :3].T @ d
        s = int((math.atan2(local[1], local[0]) + math.pi) // (2 * math.pi / params.bearing_sectors))
        if min(s, params.bearing_sectors - 1) in sectors.get(key[0], set()):
            looks.add(key)
    return len(mine) / len(looks)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2 ** 31 - 1))
def test_confirmed_agrees_with_a_brute_force_ratio_in_any_order_and_after_a_revision(seed):
    rng = np.random.default_rng(seed)
    params = FusionParams(min_detection_ratio=0.3, look_distance_m=12.0, bearing_sectors=8)
    poses = {}
    for agent in ("a", "b"):
        x0, y0, yaw = rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(-math.pi, math.pi)
        for k in range(int(rng.integers(4, 12))):
            poses[(agent, k)] = pose(x0 + 3 * k * math.cos(yaw), y0 + 3 * k * math.sin(yaw), yaw)
    keys = sorted(poses)
    trees = rng.uniform(-20, 20, (5, 2))
    observations = []
    for i in range(int(rng.integers(5, 25))):
        key = keys[int(rng.integers(len(keys)))]
        w = trees[int(rng.integers(len(trees)))] + rng.normal(0, 0.2, 2)
        observations.append(StaticObservation(i, "tree", seen_from(poses[key], w), key, 0.95))
    states = []
    for order in (observations, observations[::-1], list(rng.permutation(observations))):
        state = FusionState(params)
        state.set_poses(poses)
        for ob in order:
            state.add_observations([ob])
        states.append(state)
    moved = {k: pose(*(T[:2, 3] + rng.normal(0, 1.0, 2)), math.atan2(T[1, 0], T[0, 0])) for k, T in poses.items()
             if rng.random() < 0.5}
    for now in (poses, {**poses, **moved}):
        if now is not poses:
            for state in states:
                state.apply_poses(moved)
        summaries = []
        for state in states:
            for obj in state.objects.values():
                ratio = oracle_ratio(obj, now, observations, params)
                assert obj.confirmed == (obj.n_keyframes >= 2 and obj.existence >= 0.7 and ratio >= 0.3 - 1e-12), ratio
            summaries.append(sorted((sorted(o.members), o.confirmed) for o in state.objects.values()))
        assert summaries[0] == summaries[1] == summaries[2]
