"""Preprocessing against independent computations: a dict-of-lists voxel grid, plain norms."""
from __future__ import annotations

from collections import defaultdict

import numpy as np
from hypothesis import given, settings, strategies as st

from urbansg.core.agent_config import PreprocessConfig
from agent.preprocess import crop_range, preprocess, statistical_inliers, voxel_means


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), voxel=st.sampled_from([0.1, 0.2, 0.5]))
def test_voxel_means_equal_a_per_cell_average(seed, voxel):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-3, 3, (300, 4)).astype(np.float32)
    means, voxel_of = voxel_means(points, voxel)
    cells = defaultdict(list)
    for p in points.astype(np.float64):
        cells[tuple(np.floor(p[:3] / voxel).astype(int))].append(p)
    expected = {k: np.mean(v, axis=0) for k, v in cells.items()}
    assert len(means) == len(expected)
    for i, p in enumerate(points.astype(np.float64)):
        np.testing.assert_allclose(means[voxel_of[i]], expected[tuple(np.floor(p[:3] / voxel).astype(int))], atol=1e-5)


def test_crop_keeps_exactly_the_finite_points_in_the_range_band():
    rng = np.random.default_rng(0)
    points = rng.uniform(-100, 100, (5000, 4)).astype(np.float32)
    points[::97, 1] = np.nan
    r = np.sqrt((points[:, :3].astype(np.float64) ** 2).sum(axis=1))
    expected = np.flatnonzero(np.isfinite(r) & (r >= 2.0) & (r <= 70.0))
    np.testing.assert_array_equal(crop_range(points, 2.0, 70.0), expected)


def test_isolated_points_are_outliers_and_a_dense_surface_is_not():
    rng = np.random.default_rng(1)
    plane = np.column_stack([rng.uniform(-10, 10, 4000), rng.uniform(-10, 10, 4000), np.zeros(4000)])
    strays = rng.uniform(-10, 10, (10, 3)) + [0.0, 0.0, 25.0]
    strays[:, 2] += np.arange(10) * 6.0  # far from the plane and from each other
    keep, _ = statistical_inliers(np.vstack([plane, strays]), 8, 3.0, 1)
    assert keep[:4000].mean() > 0.995
    assert not keep[4000:].any()


def test_every_cropped_point_maps_to_the_voxel_that_averages_it():
    rng = np.random.default_rng(2)
    raw = np.column_stack([rng.uniform(-40, 40, (20000, 3)), rng.uniform(0, 1, 20000)]).astype(np.float32)
    raw[:, 2] = np.abs(raw[:, 2]) % 3.0
    scan = preprocess(raw, PreprocessConfig(voxel_size_m=0.5))
    np.testing.assert_array_equal(scan.cropped, raw[scan.cropped_index])
    kept = scan.voxel_of_cropped >= 0
    assert kept.mean() > 0.98
    for v in rng.choice(len(scan.points), 50, replace=False):
        members = scan.cropped[scan.voxel_of_cropped == v]
        np.testing.assert_allclose(scan.points[v], members.astype(np.float64).mean(axis=0), atol=1e-4)
    assert len(scan.voxels) == len(scan.points) + scan.n_outliers


def test_an_empty_band_gives_an_empty_scan():
    scan = preprocess(np.zeros((10, 4), np.float32))
    assert len(scan.points) == 0 and len(scan.cropped) == 0
