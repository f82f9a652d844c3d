"""Exact overlap of yaw-rotated boxes against independent oracles (Monte Carlo, axis-aligned products)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from urbansg.core.records import Box3
from scenegraph.boxes import GroundBox, box_in_world, fuse_boxes, iou, overlap_ratio, overlap_volume


def _random_box(rng, spread=2.0) -> GroundBox:
    return GroundBox(tuple(rng.uniform(-spread, spread, 3)), tuple(rng.uniform(0.3, 3.0, 3)), float(rng.uniform(-math.pi, math.pi)))


def _inside(points, g: GroundBox) -> np.ndarray:
    c, s = math.cos(g.yaw), math.sin(g.yaw)
    d = points - np.array(g.center)
    local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])
    return np.all(np.abs(local) <= np.array(g.size) / 2, axis=1)


def _sample_in(g: GroundBox, n, rng) -> np.ndarray:
    local = (rng.random((n, 3)) - 0.5) * np.array(g.size)
    c, s = math.cos(g.yaw), math.sin(g.yaw)
    world = np.column_stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]])
    return world + np.array(g.center)


def test_overlap_volume_matches_monte_carlo():
    rng = np.random.default_rng(11)
    n = 100_000
    checked = 0
    for _ in range(40):
        a, b = _random_box(rng, 1.0), _random_box(rng, 1.0)
        frac = _inside(_sample_in(a, n, rng), b).mean()
        estimate = frac * a.volume
        sigma = a.volume * math.sqrt(max(frac * (1 - frac), 1e-6) / n)
        assert abs(overlap_volume(a, b) - estimate) <= 5 * sigma + 1e-9, (a, b)
        checked += frac > 0.01
    assert checked >= 10  # enough cases actually overlap


def test_axis_aligned_overlap_is_the_product_of_interval_overlaps():
    rng = np.random.default_rng(5)
    for _ in range(50):
        a, b = (GroundBox(_random_box(rng).center, _random_box(rng).size, 0.0) for _ in range(2))
        expected = 1.0
        for k in range(3):
            lo = max(a.center[k] - a.size[k] / 2, b.center[k] - b.size[k] / 2)
            hi = min(a.center[k] + a.size[k] / 2, b.center[k] + b.size[k] / 2)
            expected *= max(hi - lo, 0.0)
        assert math.isclose(overlap_volume(a, b), expected, rel_tol=1e-9, abs_tol=1e-12)


def test_square_turned_45_degrees_inside_a_square():
    # unit-area square turned 45 deg inside a 2x2 square: the whole diamond (area 1) overlaps
    a = GroundBox((0.0, 0.0, 0.0), (2.0, 2.0, 1.0), 0.0)
    b = GroundBox((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), math.pi / 4)
    assert math.isclose(overlap_volume(a, b), 1.0, rel_tol=1e-12)
    assert math.isclose(overlap_ratio(a, b), 1.0, rel_tol=1e-12)
    # diamond |x-0.5| + |y-0.5| <= 1 over the square [-0.5, 0.5]^2: it leaves out the half where x + y < 0
    c = GroundBox((0.5, 0.5, 0.0), (math.sqrt(2), math.sqrt(2), 1.0), math.pi / 4)
    d = GroundBox((0.0, 0.0, 0.25), (1.0, 1.0, 1.0), 0.0)  # z overlap 0.75
    assert math.isclose(overlap_volume(c, d), 0.5 * 0.75, rel_tol=1e-12)


boxes = st.builds(lambda c, s, y: GroundBox(c, s, y),
                  st.tuples(*[st.floats(-3, 3)] * 3), st.tuples(*[st.floats(0.1, 4)] * 3), st.floats(-4, 4))


@settings(max_examples=150, deadline=None)
@given(boxes, boxes, st.floats(-math.pi, math.pi), st.tuples(st.floats(-50, 50), st.floats(-50, 50)))
def test_overlap_is_symmetric_bounded_and_rigid_invariant(a, b, turn, shift):
    v = overlap_volume(a, b)
    assert math.isclose(v, overlap_volume(b, a), rel_tol=1e-6, abs_tol=1e-9)
    assert -1e-12 <= v <= min(a.volume, b.volume) * (1 + 1e-9)
    assert 0.0 <= iou(a, b) <= 1.0 + 1e-9

    def moved(g):
        c, s = math.cos(turn), math.sin(turn)
        x, y, z = g.center
        return GroundBox((c * x - s * y + shift[0], s * x + c * y + shift[1], z), g.size, g.yaw + turn)

    assert math.isclose(overlap_volume(moved(a), moved(b)), v, rel_tol=1e-6, abs_tol=1e-7)


def test_box_in_world_applies_the_keyframe_pose():
    T = np.eye(4)
    yaw = 0.7
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:3, 3] = [100.0, -5.0, 2.0]
    half = 0.2 / 2  # box turned by 0.2 rad in the keyframe
    g = box_in_world(Box3((1.0, 0.0, 0.5), (4.0, 2.0, 1.5), (math.cos(half), 0, 0, math.sin(half))), T)
    assert np.allclose(g.center, [100 + math.cos(yaw), -5 + math.sin(yaw), 2.5])
    assert math.isclose(g.yaw, 0.9)
    assert g.size == (4.0, 2.0, 1.5)
    back = g.to_box3()
    assert math.isclose(2 * math.atan2(back.quat_wxyz[3], back.quat_wxyz[0]), 0.9)


def test_fuse_boxes_is_order_free_and_treats_quarter_turns_alike():
    a = GroundBox((0.0, 0.0, 0.0), (4.0, 2.0, 1.0), 0.0)
    b = GroundBox((0.2, 0.0, 0.0), (2.0, 4.0, 1.0), math.pi / 2)  # the same box described turned by 90 deg
    c = GroundBox((0.1, 0.1, 0.0), (4.0, 2.0, 1.0), math.pi)
    fused = fuse_boxes([a, b, c])
    assert fused == fuse_boxes([c, a, b]) == fuse_boxes([b, c, a])
    assert np.allclose(fused.size, [4.0, 2.0, 1.0])
    assert abs(math.sin(fused.yaw)) < 1e-9
    assert np.allclose(fused.center, [0.1, 0.0, 0.0])


@settings(max_examples=300, deadline=None)
@given(boxes, boxes)
def test_footprint_gap_is_shapelys_polygon_distance(a, b):
    """Oracle: shapely's distance between the two footprint polygons (z intervals apart: no gap is defined)."""
    import shapely

    from scenegraph.boxes import footprint_gap

    (a0, a1), (b0, b1) = a.z_range(), b.z_range()
    gap = footprint_gap(a, b)
    if min(a1, b1) < max(a0, b0):
        assert gap == math.inf
        return
    expected = shapely.Polygon(a.corners).distance(shapely.Polygon(b.corners))
    assert gap == pytest.approx(expected, abs=1e-9)
    assert footprint_gap(b, a) == pytest.approx(gap, abs=1e-12)
