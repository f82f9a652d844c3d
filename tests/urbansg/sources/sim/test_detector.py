"""The simulated detector's error rates match its parameters within binomial/Poisson tolerance."""
from __future__ import annotations

import numpy as np
import pytest

from urbansg.sources.sim.detector import CONFUSABLE, VOCABULARY, DetectorParams, InstanceView, SimDetector, instance_views

SHAPE = (100, 200)


def view(instance=1, kind="pole", distance=10.0, occluded=0.0) -> InstanceView:
    mask = np.zeros(SHAPE, bool)
    mask[20:60, 30:80] = True
    return InstanceView(instance, kind, int(mask.sum()), distance, occluded, mask)


def within(p_hat: float, p: float, n: int, sigmas: float = 4.5) -> bool:
    return abs(p_hat - p) <= sigmas * np.sqrt(max(p * (1 - p), 1e-4) / n)


@pytest.mark.parametrize("distance,occluded", [(0.0, 0.0), (40.0, 0.0), (20.0, 0.6), (100.0, 1.0)])
def test_miss_rate_grows_with_distance_and_occlusion_as_parametrised(distance, occluded):
    params = DetectorParams(false_positives_per_image=0.0, miss_base=0.1, miss_per_m=0.005, miss_occlusion=0.4)
    det = SimDetector(params, seed=1)
    n = 3000
    hits = sum(len(det.detect("c", [view(distance=distance, occluded=occluded)], SHAPE)) for _ in range(n))
    expected_miss = min(0.1 + 0.005 * distance + 0.4 * occluded, 1.0)
    assert within(1 - hits / n, expected_miss, n)


def test_false_positives_per_image_are_poisson_with_the_parameter():
    det = SimDetector(DetectorParams(false_positives_per_image=0.7), seed=2)
    n = 3000
    counts = [len(det.detect("c", [], SHAPE)) for _ in range(n)]
    assert abs(np.mean(counts) - 0.7) < 4.5 * np.sqrt(0.7 / n)
    assert abs(np.var(counts) - 0.7) < 0.12  # Poisson: variance equals mean


def test_label_confusion_rate_and_synonyms():
    params = DetectorParams(miss_base=0.0, miss_per_m=0.0, false_positives_per_image=0.0, confusion=0.15)
    det = SimDetector(params, seed=3)
    n = 4000
    labels = [det.detect("c", [view(kind="traffic_light")], SHAPE)[0].label for _ in range(n)]
    own = set(VOCABULARY["traffic_light"])
    other = {lab for k in CONFUSABLE["traffic_light"] for lab in VOCABULARY[k]}
    confused = sum(lab not in own for lab in labels)
    assert within(confused / n, 0.15, n)
    assert set(labels) <= own | other
    assert {"traffic light", "traffic signal"} <= set(labels)  # synonyms are both used


def test_dynamic_tracks_switch_identity_at_the_parametrised_rate():
    params = DetectorParams(miss_base=0.0, miss_per_m=0.0, false_positives_per_image=0.0, id_switch=0.05, confusion=0.0)
    det = SimDetector(params, seed=4)
    ids = [det.detect("front", [view(kind="car")], SHAPE)[0].track_id for _ in range(4000)]
    switches = sum(a != b for a, b in zip(ids[:-1], ids[1:]))
    assert within(switches / (len(ids) - 1), 0.05, len(ids) - 1)
    static = det.detect("front", [view(kind="pole")], SHAPE)[0]
    assert static.track_id is None


def test_small_instances_are_never_detected_and_boxes_cover_masks():
    det = SimDetector(DetectorParams(miss_base=0.0, miss_per_m=0.0, false_positives_per_image=0.0, box_noise_px=0.0), seed=5)
    tiny = np.zeros(SHAPE, bool)
    tiny[0:3, 0:3] = True
    assert det.detect("c", [InstanceView(1, "pole", 9, 5.0, 0.0, tiny)], SHAPE) == ()
    d = det.detect("c", [view()], SHAPE)[0]
    assert d.box_xyxy == (30.0, 20.0, 80.0, 60.0)


def test_occlusion_is_measured_against_the_projected_box():
    # a 2 m cube 10 m ahead of a camera, half of its silhouette hidden in the mask
    K = np.array([[100.0, 0, 100], [0, 100.0, 50], [0, 0, 1]])
    corners = np.array([[x, y, z] for z in (9.0, 11.0) for x in (-1, 1) for y in (-1, 1)], float)
    uv = (corners @ K.T)[:, :2] / corners[:, 2:]
    u0, v0 = np.floor(uv.min(0)).astype(int)
    u1, v1 = np.ceil(uv.max(0)).astype(int)
    mask = np.zeros(SHAPE, np.int32)
    mask[v0:v1, u0:(u0 + u1) // 2] = 3
    (v,) = instance_views(mask, {3: ("tree", corners)}, np.eye(4), K)
    assert v.kind == "tree" and abs(v.distance - 10.0) < 1e-9
    assert 0.4 < v.occluded < 0.6
