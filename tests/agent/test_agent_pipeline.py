"""The whole pipeline on a simulated drive, scored against the simulator's ground truth."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from urbansg.core.agent_config import AgentConfig, KeyframeConfig, PerceptionConfig
from agent.detectors.sim import SimulatedDetector
from urbansg.evaluation.agent_run import identity_switches, nearest_actor, static_precision_recall, to_world
from agent.runner import run
from agent.sink import MemorySink
from urbansg.core import classes


@pytest.fixture(scope="module")
def drive_output(sim_drive):
    sink, results = MemorySink(), []
    summary = run(sim_drive, AgentConfig(), SimulatedDetector(), sink, on_frame=results.append)
    return sim_drive, sink, results, summary


def test_simulated_drive_odometry_drift_is_small(drive_output):
    drive, _, results, summary = drive_output
    gt = [np.linalg.inv(drive.frames[0].gt_T_world_lidar) @ f.gt_T_world_lidar for f in drive.frames]
    distance = sum(np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(gt[:-1], gt[1:]))
    error = np.linalg.norm(results[-1].T_odom_lidar[:3, 3] - gt[-1][:3, 3])
    print(f"sim drive: {distance:.1f} m, end error {error:.2f} m = {100 * error / distance:.2f} %")
    assert distance > 20 and summary.odometry_failures == 0
    assert error / distance < 0.02


def test_keyframes_follow_the_distance_threshold(drive_output):
    drive, sink, results, _ = drive_output
    frames = {f.index: f for f in drive.frames}
    kf_frames = [k.frame_index for k in sink.keyframes]
    assert kf_frames[0] == 0 and [k.seq for k in sink.keyframes] == list(range(len(kf_frames)))
    gt = [frames[i].gt_T_world_lidar[:3, 3] for i in kf_frames]
    gaps = np.linalg.norm(np.diff(gt, axis=0), axis=1)
    assert np.all(gaps > 7.5) and np.all(gaps < 9.0), gaps  # 8 m at 0.8 m per frame
    travelled = np.linalg.norm(frames[len(frames) - 1].gt_T_world_lidar[:3, 3] - gt[0])
    assert len(kf_frames) == int(travelled // 8.0) + 1
    for k in sink.keyframes:
        assert k.points.dtype == np.float32 and k.points.shape[1] == 4 and k.labels.dtype == np.uint32
        np.testing.assert_allclose(k.T_odom_keyframe, results[k.frame_index].T_odom_lidar)


def test_keyframe_point_labels_agree_with_the_simulated_labels(drive_output):
    """Per labelled keyframe point, the class the agent wrote against the simulator's label of that return.
    Observations of a wrong detection (the simulated detector confuses labels and adds false boxes; the
    precision test counts those) are scored separately: here the agent's own part is measured, how well it
    keeps an object's points apart from the background behind it."""
    drive, sink, _, _ = drive_output
    agree = labelled = wrong_objects = objects = 0
    for k in sink.keyframes:
        frame = drive.frames[k.frame_index]
        has = (k.labels & 0xFFFF) > 0
        _, nearest = cKDTree(frame.points[:, :3]).query(k.points[has, :3])
        truth = np.array([classes.STATIC_OF_MOVING.get(int(t), int(t)) for t in frame.labels[nearest] & 0xFFFF])
        truth[truth == classes.VEGETATION] = classes.TRUNK  # a tree's crown and trunk are both "tree"
        mine, instance = k.labels[has] & 0xFFFF, k.labels[has] >> 16
        for n in np.unique(instance):
            own = instance == n
            assert len(np.unique(mine[own])) == 1  # one class per observation
            objects += 1
            if np.mean(mine[own] == truth[own]) < 0.5:  # the detection itself was wrong
                wrong_objects += 1
                continue
            agree += int(np.sum(mine[own] == truth[own]))
            labelled += int(own.sum())
    print(f"keyframe labels: {agree}/{labelled} points agree; {wrong_objects} of {objects} observations from wrong detections")
    assert labelled > 100
    assert agree / labelled > 0.8, agree / labelled
    assert wrong_objects <= 0.25 * objects


def test_static_objects_precision_and_recall(drive_output):
    drive, _, results, _ = drive_output
    observed, visible = [], set()
    for r in results:
        if r.keyframe_seq is None:
            continue
        frame = drive.frames[r.index]
        observed += [(o.label, to_world(frame.gt_T_world_lidar, o.centroid)[0]) for o in r.static]
        for camera in frame.cameras:
            ids, counts = np.unique(camera.instance_mask, return_counts=True)
            visible |= {int(i) for i, n in zip(ids, counts) if i and n >= 0.005 * camera.instance_mask.size}
    pr = static_precision_recall(observed, drive.sim.world.objects, visible)
    print(f"static objects: precision {pr.precision:.2f} ({pr.true_positives}/{pr.observations}), "
          f"recall {pr.recall:.2f} ({pr.found}/{pr.visible})")
    assert pr.observations >= 5 and pr.visible >= 3
    assert pr.precision >= 0.7 and pr.recall >= 0.5


def test_dynamic_sightings_are_on_the_actors_with_stable_ids(drive_output):
    drive, sink, results, _ = drive_output
    keyframe_pose = {k.seq: drive.frames[k.frame_index].gt_T_world_lidar for k in sink.keyframes}
    sightings, on_actor, total = [], 0, 0
    for seq, _, _, dynamic in sink.batches:  # positions are in the keyframe frame: check that transform too
        for s in dynamic:
            world = to_world(keyframe_pose[seq], s.observation.centroid)[0]
            actor = nearest_actor(drive.sim, s.stamp, world)
            total += 1
            if actor is not None:
                on_actor += 1
                sightings.append((int(round(s.stamp * 10)), s.observation.camera_id, actor, s.track_id))
    switches, matched = identity_switches(sightings)
    print(f"dynamic: {total} sightings, {on_actor} on an actor, {switches} identity switches")
    assert total >= 10 and on_actor / total >= 0.8
    assert switches <= max(1, matched // 10)


def test_observation_batches_refer_to_earlier_keyframes_in_order(drive_output):
    _, sink, _, summary = drive_output
    seen = set()
    last = {}
    for seq, batch, static, dynamic in sink.batches:
        assert seq in {k.seq for k in sink.keyframes}
        assert batch == last.get(seq, -1) + 1
        last[seq] = batch
        assert static or dynamic
        seen.add(seq)
    assert summary.odometry_failures == 0 and summary.keyframes == len(sink.keyframes)


def test_dynamic_points_can_be_removed_from_keyframes(sim_drive):
    frames = type(sim_drive)(sim_drive.frames[:8])
    every_frame = KeyframeConfig(distance_m=0.5)
    full, removed = MemorySink(), MemorySink()
    run(frames, AgentConfig(keyframes=every_frame), SimulatedDetector(), full)
    run(frames, AgentConfig(keyframes=every_frame, perception=PerceptionConfig(remove_dynamic_points=True)),
        SimulatedDetector(), removed)
    dynamic = [classes.CAR, classes.PERSON, classes.BICYCLIST]
    n_dynamic = [int(np.isin(k.labels & 0xFFFF, dynamic).sum()) for k in full.keyframes]
    assert sum(n_dynamic) > 0  # some keyframes saw tracked movers
    for a, b, n in zip(full.keyframes, removed.keyframes, n_dynamic):
        assert not np.isin(b.labels & 0xFFFF, dynamic).any()
        assert len(b.points) == len(a.points) - n
