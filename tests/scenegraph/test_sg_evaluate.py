"""Metrics on hand-computed cases."""
from __future__ import annotations

import math

import pytest

from scenegraph.boxes import GroundBox
from urbansg.core.scenegraph_config import EvalParams
from scenegraph.evaluate import LabelledBox, f1_score, intersection_scores, static_object_scores


def test_intersections_paper_protocol_nearest_reference_under_50_m():
    predicted = [(0, 0), (60, 0), (500, 0), (5, 5)]
    reference = [(10, 0), (1000, 0)]
    s = intersection_scores(predicted, reference)
    # (0,0): 10 m, (60,0): exactly 50 m (not < 50), (500,0): 490 m, (5,5): 7 m -> 2 of 4 correct
    assert s.precision == 0.5 and s.recall == 0.5 and s.f1 == 0.5
    one = intersection_scores(predicted, reference, EvalParams(intersections_one_to_one=True))
    assert one.n_matched == 1 and one.precision == 0.25 and one.recall == 0.5  # two predictions share one reference
    assert intersection_scores([], reference).recall == 0.0


def test_paper_numbers_are_consistent_with_f1():
    assert f1_score(0.767, 1.0) == pytest.approx(0.868, abs=1e-3)


def box(x, y, size=(1.0, 1.0, 2.0), yaw=0.0):
    return GroundBox((x, y, 1.0), size, yaw)


def test_static_objects_match_by_class_and_centre_distance_one_to_one():
    reference = [LabelledBox("tree", box(0, 0)), LabelledBox("tree", box(10, 0)), LabelledBox("traffic sign", box(20, 0))]
    predicted = [LabelledBox("tree", box(0.5, 0)),  # IoU 1/3: overlap 0.5 of 1.5
                 LabelledBox("tree", box(0.2, 0)),  # second prediction of the same tree: a false positive
                 LabelledBox("traffic light", box(20, 0)),  # wrong class
                 LabelledBox("tree", box(10, 0))]  # exact
    s = static_object_scores(predicted, reference)
    assert s.n_matched == 2 and s.precision == 0.5 and math.isclose(s.recall, 2 / 3)
    # the optimal assignment pairs (0.2, 0) with the first tree: IoU 0.8 / 1.2
    assert math.isclose(s.diagnostics["mIoU"], (0.8 / 1.2 + 1.0) / 2)
    assert s.diagnostics["per_class"]["traffic sign"]["matched"] == 0
