"""The ByteTrack-style tracker on scripted motion; identity switches counted by the test itself."""
from __future__ import annotations

import numpy as np

from agent.config import TrackingConfig
from agent.tracking import ByteTracker, iou_matrix
from datasets.base import Detection2D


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
