"""Static object fusion: order independence, joins and undone joins, incremental = brute force, cost."""
from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from urbansg.core.records import Box3
from scenegraph.boxes import GroundBox, overlap_ratio
from urbansg.core.scenegraph_config import FusionParams
from scenegraph.fusion import FusionState, StaticObservation
from urbansg.core.errors import ValidationError


def pose(x=0.0, y=0.0, yaw=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = [x, y]
    return T


def box(x, y, z=1.0, size=(1.0, 1.0, 2.0), yaw=0.0) -> Box3:
    return Box3((x, y, z), size, (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))


def partition(state: FusionState) -> set[frozenset]:
    return {o.members for o in state.objects.values()}


def snapshot(state: FusionState) -> set:
    return {(o.members, o.label, tuple(round(v, 9) for v in (*o.box.center, *o.box.size, math.sin(2 * o.box.yaw))))
            for o in state.objects.values()}


class ModelStore:
    """Replays diff events with the store verbs' preconditions: the events must describe the change."""

    def __init__(self):
        self.nodes: dict[int, frozenset] = {}

    def apply(self, diff) -> None:
        for e in diff.events:
            if e.kind == "create":
                assert e.object_id not in self.nodes
                self.nodes[e.object_id] = diff.objects[e.object_id].members
            elif e.kind in ("update", "retransform"):
                assert e.object_id in self.nodes
                if e.kind == "retransform":
                    assert self.nodes[e.object_id] == diff.objects[e.object_id].members
                self.nodes[e.object_id] = diff.objects[e.object_id].members
            elif e.kind == "merge":
                assert e.object_id in self.nodes and e.others and all(a in self.nodes for a in e.others)
                for a in e.others:
                    del self.nodes[a]
                self.nodes[e.object_id] = diff.objects[e.object_id].members
            elif e.kind == "split":
                assert e.object_id in self.nodes and e.others and not any(p in self.nodes for p in e.others)
                for p in (e.object_id, *e.others):
                    self.nodes[p] = diff.objects[p].members
            elif e.kind == "delete":
                del self.nodes[e.object_id]
            else:
                raise AssertionError(e.kind)

    def matches(self, state: FusionState) -> bool:
        return self.nodes == {i: o.members for i, o in state.objects.items()}


# --- order independence -----------------------------------------------------------------------------
def _scene(seed: int, n_objects: int, per_object: int) -> tuple[list[StaticObservation], dict]:
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-30, 30, (n_objects, 2))
    obs, poses = [], {}
    for k in range(n_objects * per_object):
        c = centres[k % n_objects] + rng.normal(0, 0.4, 2)
        key = ("agent", k)
        T = pose(*rng.uniform(-40, 40, 2), rng.uniform(-3, 3))
        local = np.linalg.inv(T) @ np.array([c[0], c[1], 1.0, 1.0])
        label = ("tree", "traffic sign")[k % n_objects % 2]
        obs.append(StaticObservation(k, label, box(local[0], local[1], size=tuple(rng.uniform(0.6, 1.6, 3)),
                                                   yaw=float(rng.uniform(-3, 3))), key))
        poses[key] = T
    return obs, poses


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 12), st.integers(1, 4), st.randoms(use_true_random=False),
       st.integers(1, 5))
def test_final_objects_do_not_depend_on_observation_order(seed, n_objects, per_object, rnd, n_batches):
    obs, poses = _scene(seed, n_objects, per_object)
    reference = FusionState()
    reference.add_observations(obs, poses)
    shuffled = list(obs)
    rnd.shuffle(shuffled)
    cuts = sorted(rnd.randrange(len(shuffled) + 1) for _ in range(n_batches - 1))
    state, store = FusionState(), ModelStore()
    for a, b in zip([0, *cuts], [*cuts, len(shuffled)]):
        store.apply(state.add_observations(shuffled[a:b], {o.keyframe: poses[o.keyframe] for o in shuffled[a:b]}))
    assert snapshot(state) == snapshot(reference)
    assert store.matches(state)


# --- two agents, join and undo ------------------------------------------------------------------------
def test_one_tree_seen_by_two_agents_merges_when_maps_join_and_splits_when_undone():
    tree_world = np.array([12.0, 3.0])
    T_a = pose(0, 0, 0.0)
    T_b_true = pose(20.0, -4.0, 1.2)  # agent b's keyframe, truly
    T_b_unjoined = pose(500.0, 200.0, 0.0) @ T_b_true  # before the maps join: shifted like the paper's test
    local_b = np.linalg.inv(T_b_true) @ np.array([*tree_world, 1.0, 1.0])
    obs = [StaticObservation("a/7/0", "tree", box(*tree_world, size=(3, 3, 6)), ("a", 7)),
           StaticObservation("b/2/0", "tree", box(local_b[0] + 0.3, local_b[1], size=(3.2, 2.8, 6), yaw=-1.2), ("b", 2))]
    state, store = FusionState(), ModelStore()
    store.apply(state.add_observations(obs, {("a", 7): T_a, ("b", 2): T_b_unjoined}))
    assert len(state) == 2
    first = {o.members: i for i, o in state.objects.items()}

    joined = state.apply_poses({("b", 2): T_b_true})
    store.apply(joined)
    assert len(state) == 1 and [e.kind for e in joined.events] == ["merge"]
    (survivor,) = state.objects
    assert survivor in first.values() and joined.removed == tuple(set(first.values()) - {survivor})
    assert np.allclose(state.objects[survivor].position[:2], tree_world + [0.15, 0.0], atol=0.3)
    assert state.objects[survivor].n_keyframes == 2

    undone = state.apply_poses({("b", 2): T_b_unjoined})
    store.apply(undone)
    assert [e.kind for e in undone.events] == ["split"] and undone.events[0].object_id == survivor
    assert partition(state) == set(first)
    assert store.matches(state)
    assert not set(state.objects) & set(joined.removed)  # absorbed ids are never reused


def test_moving_a_keyframe_without_changing_membership_is_a_retransform():
    state = FusionState()
    state.add_observations([StaticObservation(1, "traffic light", box(5, 0), ("a", 1))], {("a", 1): pose()})
    (oid,) = state.objects
    diff = state.apply_poses({("a", 1): pose(0.5, 0.0)})
    assert [(e.kind, e.object_id) for e in diff.events] == [("retransform", oid)]
    assert np.allclose(diff.objects[oid].position, (5.5, 0.0, 1.0))
    assert state.apply_poses({("a", 1): pose(0.5, 0.0)}).events == ()  # same pose again: nothing


def test_a_bridging_observation_merges_and_removing_it_splits():
    state, store = FusionState(), ModelStore()
    store.apply(state.add_observations([StaticObservation(1, "tree", box(0, 0), "k"),
                                        StaticObservation(2, "tree", box(1.8, 0), "k")], {"k": pose()}))
    assert len(state) == 2
    store.apply(d := state.add_observations([StaticObservation(3, "tree", box(0.9, 0), "k")]))
    assert [e.kind for e in d.events] == ["merge"] and len(state) == 1
    store.apply(d := state.remove_observations([3]))
    assert [e.kind for e in d.events] == ["split"] and partition(state) == {frozenset({1}), frozenset({2})}
    store.apply(d := state.remove_observations([1, 2]))
    assert sorted(e.kind for e in d.events) == ["delete", "delete"] and len(state) == 0
    assert store.matches(state)


def test_classes_never_mix_without_a_confusable_group_and_unfused_classes_are_ignored():
    separate = FusionParams(confusable=())
    state = FusionState(separate)
    state.add_observations([StaticObservation(1, "tree", box(0, 0), "k"), StaticObservation(2, "traffic sign", box(0, 0), "k"),
                            StaticObservation(3, "pole", box(0, 0), "k"), StaticObservation(4, "car", box(0, 0), "k")],
                           {"k": pose()})
    assert partition(state) == {frozenset({1}), frozenset({2}), frozenset({3})}  # a car is not a static object
    (pole,) = [o for o in state.objects.values() if o.label == "pole"]
    assert not pole.confirmed  # poles are fused (they take part in the vote) but are not an output class
    with_poles = FusionState(FusionParams(classes=("tree", "pole"), vote_only_classes=(), min_keyframes=1))
    with_poles.add_observations([StaticObservation(3, "pole", box(0, 0), "k")], {"k": pose()})
    assert len(with_poles) == 1 and next(iter(with_poles.objects.values())).confirmed


# --- incremental against a brute-force oracle ----------------------------------------------------------
LINK_M = {"tree": 1.0, "traffic sign": 1.0, "traffic light": 1.0, "pole": 1.5}  # the documented defaults, restated
GAP_M = {"tree": 0.5}  # not the default (off): these tests run the fusion and the oracle with it on
WITH_GAP = FusionParams(link_gap_m=tuple(GAP_M.items()))
CONFUSABLE = {"tree", "traffic sign", "traffic light", "pole"}


def _oracle_partition(obs, poses, threshold) -> set[frozenset]:
    """All pairs, boxes moved into the world by hand (yaw-only poses), networkx components. Link rule as
    documented: same class: overlap >= threshold, centres within the class's link distance, or footprints
    (shapely polygons, z intervals overlapping) within its link gap; two classes of the confusable group: half of
    the smaller box shared."""
    world = {}
    for o in obs:
        T = poses[o.keyframe]
        c = T @ np.array([*o.box.center, 1.0])
        yaw = 2 * math.atan2(o.box.quat_wxyz[3], o.box.quat_wxyz[0]) + math.atan2(T[1, 0], T[0, 0])
        world[o.obs_id] = (o.label, GroundBox(tuple(c[:3]), o.box.size, yaw))
    g = nx.Graph()
    g.add_nodes_from(world)
    ids = sorted(world)
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            (la, ga), (lb, gb) = world[a], world[b]
            centre_m = math.dist(ga.center[:2], gb.center[:2])
            z_apart = min(ga.z_range()[1], gb.z_range()[1]) < max(ga.z_range()[0], gb.z_range()[0])
            gap_m = math.inf if z_apart else shapely.Polygon(ga.corners).distance(shapely.Polygon(gb.corners))
            if la == lb and (overlap_ratio(ga, gb) >= threshold or centre_m <= LINK_M.get(la, 0.0)
                             or gap_m <= GAP_M.get(la, -1.0)):
                g.add_edge(a, b)
            elif la != lb and {la, lb} <= CONFUSABLE and overlap_ratio(ga, gb) >= 0.5:
                g.add_edge(a, b)
    return {frozenset(c) for c in nx.connected_components(g)}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_incremental_pose_revisions_equal_a_brute_force_recomputation(seed):
    rng = np.random.default_rng(seed)
    obs, poses = _scene(seed, 25, 3)
    state, store = FusionState(WITH_GAP), ModelStore()
    store.apply(state.add_observations(obs, poses))
    assert partition(state) == _oracle_partition(obs, poses, 0.01)
    kinds = set()
    for _ in range(8):
        keys = [obs[k].keyframe for k in rng.choice(len(obs), size=int(rng.integers(1, 12)), replace=False)]
        changed = {k: pose(rng.normal(0, 1.0), rng.normal(0, 1.0), rng.normal(0, 0.05)) @ poses[k] for k in keys}
        poses.update(changed)
        diff = state.apply_poses(changed)
        store.apply(diff)
        kinds |= {e.kind for e in diff.events}
        assert partition(state) == _oracle_partition(obs, poses, 0.01)
        assert store.matches(state)
    assert {"merge", "split", "retransform"} <= kinds  # the scenario exercises regrouping


def test_cost_of_a_pose_change_scales_with_what_moved_not_the_map():
    rng = np.random.default_rng(3)
    obs, poses = [], {}
    for k in range(3000):  # 3000 trees along a 6 km street, one keyframe per observation
        key = ("a", k)
        poses[key] = pose(2.0 * k, 0.0)
        obs.append(StaticObservation(k, "tree", box(rng.normal(0, 0.2), 5.0 + rng.normal(0, 0.2)), key))
    state = FusionState(WITH_GAP)
    state.add_observations(obs, poses)
    diff = state.apply_poses({("a", 1500): pose(2.0 * 1500 + 0.3, 0.0)})
    assert diff.diagnostics["moved_observations"] == 1
    assert diff.diagnostics["overlap_tests"] < 20
    assert diff.diagnostics["recomputed_observations"] < 20
    poses[("a", 1500)] = pose(2.0 * 1500 + 0.3, 0.0)
    local = {c for c in _oracle_partition(obs[1400:1600], poses, 0.01) if 1450 <= min(c) and max(c) < 1550}
    assert local and local <= partition(state)


# --- validation and points ----------------------------------------------------------------------------
def test_bad_input_is_refused_naming_the_field():
    state = FusionState()
    with pytest.raises(ValidationError) as err:
        state.add_observations([StaticObservation(1, "tree", box(0, 0), "nowhere")])
    assert err.value.field == "observations[0].keyframe"
    with pytest.raises(ValidationError):
        state.add_observations([], {"k": np.full((4, 4), np.nan)})
    state.add_observations([StaticObservation(1, "tree", box(0, 0), "k")], {"k": pose()})
    with pytest.raises(ValidationError) as err:
        state.add_observations([StaticObservation(1, "tree", box(0, 0), "k")])
    assert err.value.field == "observations[0].obs_id"
    with pytest.raises(ValidationError):
        state.add_observations([], {"k": pose(1.0)})  # a placed keyframe moves only through apply_poses


def test_observations_of_maps_not_yet_joined_never_associate_and_merge_when_the_maps_join():
    """Two unjoined maps share no frame: a tree of map b that lands on a tree of map a in numbers is another
    object; when b joins a (new poses in a's frame and a's map id), the same tree merges; a map change alone
    (same numbers) re-associates too."""
    tree = box(5.0, 2.0, size=(3, 3, 6))
    obs = [StaticObservation("a/0/0", "tree", tree, ("a", 0)), StaticObservation("b/0/0", "tree", tree, ("b", 0)),
           StaticObservation("b/1/0", "tree", box(9.0, 2.0, size=(3, 3, 6)), ("b", 1))]
    state, store = FusionState(), ModelStore()
    state.assign_maps({("a", 0): "map-a", ("b", 0): "map-b", ("b", 1): "map-b"})
    store.apply(state.add_observations(obs, {("a", 0): pose(), ("b", 0): pose(), ("b", 1): pose(-4.0, 0.0)}))
    assert partition(state) == {frozenset({"a/0/0"}), frozenset({"b/0/0", "b/1/0"})}
    joined = state.apply_poses({}, maps={("b", 0): "map-a", ("b", 1): "map-a"})  # b's frame happened to be a's
    store.apply(joined)
    assert partition(state) == {frozenset({"a/0/0", "b/0/0", "b/1/0"})}
    assert [e.kind for e in joined.events] == ["merge"] and store.matches(state)
    with pytest.raises(ValidationError, match=r"maps\["):
        state.assign_maps({("a", 0): "map-b"})  # a keyframe with observations changes map only by apply_poses


@pytest.mark.parametrize("seed", [3, 4])
def test_partition_with_maps_equals_the_oracle_per_map(seed):
    """Random maps per keyframe, then joins: the components are the oracle's components within each map."""
    rng = np.random.default_rng(seed)
    obs, poses = _scene(seed, 25, 3)
    maps = {k: f"m{int(rng.integers(3))}" for k in poses}
    state = FusionState(WITH_GAP)
    state.assign_maps(maps)
    state.add_observations(obs, poses)

    def oracle():
        out = set()
        for m in set(maps.values()):
            mine = [o for o in obs if maps[o.keyframe] == m]
            out |= _oracle_partition(mine, poses, 0.01) if mine else set()
        return out

    assert partition(state) == oracle()
    for joined in ("m1", "m2"):  # m1 joins m0, then m2 does
        change = {k: "m0" for k, m in maps.items() if m == joined}
        maps.update(change)
        state.apply_poses({}, maps=change)
        assert partition(state) == oracle()
