"""The ByteTrack-style tracker on scripted motion; identity switches counted by the test itself."""
from __future__ import annotations

import numpy as np

from urbansg.core.agent_config import TrackingConfig
from agent.tracking import ByteTracker, iou_matrix
from urbansg.sources.base import Detection2D


def test_iou_matrix_matches_hand_computed_values():
    a = np.array([[0, 0, 10, 10], [0, 0, 2, 2]], float)
    b = np.array([[5, 5, 15, 15], [20, 20, 30, 30]], float)
    np.testing.assert_allclose(iou_matrix(a, b), [[25 / 175, 0.0], [0.0, 0.0]])


def scripted_objects(frames: int):
    """Three boxes: two crossing horizontally (one occluding the other for a while), one static."""
    for t in range(frames):
        yield t, [(1, np.array([10 + 6 * t, 100, 60 + 6 * t, 150], float)),
                  (2, np.array([300 - 6 * t, 105, 350 - 6 * t, 155], float)),
                  (3, np.array([500, 200, 540, 280], float))]


def test_identities_survive_misses_weak_detections_and_crossings():
    rng = np.random.default_rng(0)
    tracker = ByteTracker(TrackingConfig(min_hits=1))
    history: dict[int, list[int]] = {1: [], 2: [], 3: []}
    for t, objects in scripted_objects(45):
        dets, truth = [], []
        for gt_id, box in objects:
            if rng.random() < 0.15:  # missed
                continue
            occluded = gt_id == 2 and 20 <= t <= 26  # crossing: a weak detection only
            score = 0.2 if occluded else float(rng.uniform(0.6, 0.95))
            dets.append(Detection2D("car", score, tuple(box + rng.normal(0, 1.0, 4)), None))
            truth.append(gt_id)
        if rng.random() < 0.3:  # a spurious low-confidence box elsewhere
            dets.append(Detection2D("car", 0.15, (200.0, 300.0, 220.0, 330.0), None))
            truth.append(0)
        for tracked in tracker.update(dets):
            gt_id = truth[dets.index(tracked.detection)]
            if gt_id:
                history[gt_id].append(tracked.track_id)
    switches = sum(int(np.sum(np.diff(ids) != 0)) for ids in history.values())
    assert switches == 0, history
    assert all(len(ids) > 30 for ids in history.values())
    assert len({ids[0] for ids in history.values()}) == 3


def test_min_hits_withholds_one_off_boxes_and_lost_tracks_expire():
    tracker = ByteTracker(TrackingConfig(min_hits=2, max_misses=2))
    box = Detection2D("car", 0.9, (0.0, 0.0, 10.0, 10.0), None)
    assert tracker.update([box]) == []
    assert [t.track_id for t in tracker.update([box])] == [1]
    for _ in range(3):
        tracker.update([])
    assert tracker.tracks == []
    assert tracker.update([box]) == []  # a new track, not yet confirmed


def turning_camera_detections(rng, frames: int = 40):
    """Five objects standing in a row in front of a camera that swings left and right by up to 10 degrees
    per frame (a vehicle turning at junctions): every box shifts by tens of pixels at once, the
    objects by more than their own spacing. Yields (camera rotation since the previous frame, detections,
    ground-truth ids)."""
    K = np.array([[160.0, 0, 160], [0, 160.0, 90], [0, 0, 1]])
    objects = np.array([[x, 0.5, 10.0] for x in (-4.0, -2.0, 0.0, 2.0, 4.0)])  # camera frame at frame 0
    yaw_prev = 0.0
    for t in range(frames):
        yaw = 0.45 * np.sin(t / 2.5)  # rad; the change per frame reaches 0.18 rad, all objects stay in view
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # world -> camera (rotation about the image y axis)
        dc, ds = np.cos(yaw - yaw_prev), np.sin(yaw - yaw_prev)
        R_cur_prev = np.array([[dc, 0, ds], [0, 1, 0], [-ds, 0, dc]])
        yaw_prev = yaw
        dets, truth = [], []
        for gt_id, p in enumerate(objects, start=1):
            q = R @ p
            u, v = (K @ q)[:2] / q[2]
            half = 160.0 * 0.35 / q[2]
            if q[2] < 1 or not 0 <= u < 320 or rng.random() < 0.1:
                continue
            box = np.array([u - half, v - 2 * half, u + half, v + 2 * half]) + rng.normal(0, 0.5, 4)
            dets.append(Detection2D("pedestrian", float(rng.uniform(0.6, 0.9)), tuple(box), None))
            truth.append(gt_id)
        yield K, R_cur_prev, dets, truth


def count_switches(compensate: bool) -> tuple[int, int]:
    from agent.tracking import rotation_homography

    rng = np.random.default_rng(3)
    tracker = ByteTracker(TrackingConfig(min_hits=1))
    last, switches, seen = {}, 0, 0
    for t, (K, R_cur_prev, dets, truth) in enumerate(turning_camera_detections(rng)):
        H = rotation_homography(K, R_cur_prev) if compensate and t else None
        for tracked in tracker.update(dets, H):
            gt_id = truth[tracked.index]
            switches += gt_id in last and last[gt_id] != tracked.track_id
            last[gt_id] = tracked.track_id
            seen += 1
    return switches, seen


def test_compensating_the_camera_rotation_keeps_identities_through_turns():
    without, seen_without = count_switches(compensate=False)
    with_h, seen_with = count_switches(compensate=True)
    print(f"turning camera: {without} identity switches without rotation compensation, {with_h} with "
          f"({seen_with} sightings)")
    assert seen_with > 100 and seen_without > 100
    assert without >= 5  # the scenario is hard for a constant-velocity image model
    assert with_h == 0


def test_warped_boxes_follow_a_rotation_homography():
    from agent.tracking import rotation_homography, warp_boxes

    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    a = 0.1
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    box = np.array([[40.0, 30.0, 60.0, 50.0]])
    corners = np.array([[x, y, 1.0] for x in (40, 60) for y in (30, 50)])
    moved = (K @ R @ np.linalg.inv(K) @ corners.T).T
    moved = moved[:, :2] / moved[:, 2:]
    np.testing.assert_allclose(warp_boxes(box, rotation_homography(K, R))[0],
                               [*moved.min(axis=0), *moved.max(axis=0)], atol=1e-9)
    np.testing.assert_allclose(warp_boxes(box, np.eye(3)), box)
