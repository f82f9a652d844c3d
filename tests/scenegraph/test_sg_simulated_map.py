"""End to end on a simulated city: three agents observe the simulator's static objects from their
keyframes (noisy boxes, synonym labels), each in its own unjoined map; joining the maps merges the
objects seen by several agents, and the result is scored against the simulator's ground truth."""
from __future__ import annotations

import math

import numpy as np
import pytest

from urbansg.core.records import Box3
from scenegraph.boxes import GroundBox
from scenegraph.evaluate import LabelledBox, static_object_scores
from scenegraph.fusion import FusionState, StaticObservation
from scenegraph.labels import canonical_label

SIM_KIND_TO_CLASS = {"tree": "tree", "traffic_sign": "traffic sign", "traffic_light": "traffic light"}
RANGE_M = 30.0


@pytest.fixture(scope="module")
def observed_city():
    from urbansg.sources.sim.detector import VOCABULARY
    from urbansg.sources.sim.procedural import procedural_layout
    from urbansg.sources.sim.routes import overlapping_routes
    from urbansg.sources.sim.world import WorldParams, build_world

    world = build_world(procedural_layout(3, blocks=(4, 4)), seed=3, params=WorldParams(street_tree_probability=0.25))
    routes = overlapping_routes(world.graph, 3, np.random.default_rng([3, 7]), world.layout.drive_side)
    objects = [o for o in world.objects if o.kind in SIM_KIND_TO_CLASS]
    rng = np.random.default_rng(0)
    obs, true_poses, unjoined_poses, seen = [], {}, {}, set()
    for k, route in enumerate(routes):
        T_offset = np.eye(4)
        T_offset[:2, 3] = (500.0 * (k + 1), 200.0 * (k + 1))  # unknown initial poses, as in the paper's test
        for seq, s in enumerate(np.arange(0.0, route.lane.length, 8.0)):  # a keyframe every 8 m
            key = (f"agent{k}", seq)
            T = route.T_world_vehicle(route.time_at(s))
            true_poses[key], unjoined_poses[key] = T, T_offset @ T
            for o in objects:
                if math.dist(o.center[:2], T[:2, 3]) > RANGE_M or rng.random() < 0.3:  # missed detections
                    continue
                centre = np.linalg.inv(T) @ np.array([*o.center, 1.0])
                yaw = o.yaw - math.atan2(T[1, 0], T[0, 0]) + rng.normal(0, 0.05)
                noise = 0.1 * min(o.size[0], o.size[1])  # thin signs fragment under larger noise (docs/SCENEGRAPH.md)
                box = Box3(tuple(centre[:3] + rng.normal(0, noise, 3)), tuple(np.array(o.size) * rng.uniform(0.85, 1.15, 3)),
                           (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))
                word = VOCABULARY[o.kind][int(rng.integers(len(VOCABULARY[o.kind])))]
                obs.append(StaticObservation((key, o.id), canonical_label(word).cls, box, key))
                seen.add(o.id)
    truth = [LabelledBox(SIM_KIND_TO_CLASS[o.kind], GroundBox(tuple(o.center), tuple(o.size), o.yaw))
             for o in objects if o.id in seen]
    return obs, true_poses, unjoined_poses, truth


def _predicted(state):
    return [LabelledBox(o.label, o.box) for o in state.objects.values()]


def test_joining_the_maps_merges_objects_seen_by_several_agents(observed_city):
    obs, true_poses, unjoined_poses, truth = observed_city
    state = FusionState()
    state.add_observations(obs, unjoined_poses)
    before = len(state)
    assert static_object_scores(_predicted(state), truth).n_matched < len(truth) / 2  # agents 1-3 are shifted
    diff = state.apply_poses(true_poses)
    kinds = diff.kinds()
    assert kinds.get("merge", 0) > 0 and len(state) < before
    scores = static_object_scores(_predicted(state), truth)
    assert scores.precision > 0.95 and scores.recall > 0.95, scores
    assert scores.diagnostics["mIoU"] > 0.6
    multi_agent = [o for o in state.objects.values() if len({m[0][0] for m in o.members}) > 1]
    assert multi_agent

    undo = state.apply_poses(unjoined_poses)
    assert undo.kinds().get("split", 0) > 0 and len(state) == before
