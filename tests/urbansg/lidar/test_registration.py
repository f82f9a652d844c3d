"""small_gicp registration recovers known transforms; fitness separates right from wrong places."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from urbansg.lidar.registration import fitness_score, prepare_scan, register


def street(rng: np.random.Generator, n: int = 20_000) -> np.ndarray:
    """Ground, two walls with doorways, poles: enough structure to constrain all six degrees of freedom."""
    g = np.column_stack([rng.uniform(-30, 30, n // 2), rng.uniform(-8, 8, n // 2), rng.normal(0, 0.01, n // 2)])
    wall_x = rng.uniform(-30, 30, n // 4)
    w = np.column_stack([wall_x, np.where(rng.random(n // 4) < 0.5, -8.0, 8.0) + 0.3 * np.sin(wall_x),
                         rng.uniform(0, 6, n // 4)])
    k = n - len(g) - len(w)
    p = np.column_stack([rng.choice(np.arange(-25, 26, 7.0), k) + rng.normal(0, 0.1, k),
                         rng.choice([-5.0, 4.0], k) + rng.normal(0, 0.1, k), rng.uniform(0, 4, k)])
    return np.vstack([g, w, p])


def transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


@settings(max_examples=8, deadline=None)
@given(yaw=st.floats(-0.15, 0.15), dx=st.floats(-1.0, 1.0), dy=st.floats(-1.0, 1.0))
def test_recovers_a_known_offset(yaw, dx, dy):
    rng = np.random.default_rng(0)
    target_pts = street(rng)
    T_target_source = np.eye(4)
    T_target_source[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T_target_source[:3, 3] = (dx, dy, 0.05)
    source_pts = transform(target_pts, np.linalg.inv(T_target_source)) + rng.normal(0, 0.01, target_pts.shape)
    result = register(prepare_scan(target_pts), prepare_scan(source_pts))
    assert result.converged
    error = np.linalg.inv(T_target_source) @ result.T_target_source
    assert np.linalg.norm(error[:3, 3]) < 0.05
    assert Rotation.from_matrix(error[:3, :3]).magnitude() < np.radians(0.5)
    assert result.fitness < 0.05


def test_fitness_matches_an_independent_nearest_neighbour_computation():
    rng = np.random.default_rng(1)
    target, source = prepare_scan(street(rng)), prepare_scan(street(np.random.default_rng(2)))
    T = np.eye(4)
    T[:3, 3] = (0.5, 0.2, 0.0)
    d, _ = cKDTree(target.points).query(transform(source.points, T))
    expected = float(np.mean(d[d <= 2.0] ** 2))
    assert fitness_score(target, source, T, gate=2.0) == pytest.approx(expected, rel=1e-6)


def test_a_different_place_scores_worse_than_the_same_place():
    rng = np.random.default_rng(3)
    place = street(rng)
    other = street(np.random.default_rng(99)) * np.array([1.3, 0.7, 1.0])
    target = prepare_scan(place)
    same = register(target, prepare_scan(place + rng.normal(0, 0.02, place.shape)))
    different = register(target, prepare_scan(other))
    assert same.fitness < 0.01 < different.fitness


def test_too_few_points_is_a_clear_error():
    with pytest.raises(ValueError, match="needs more than"):
        prepare_scan(np.zeros((5, 3)))
