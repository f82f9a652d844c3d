"""Degeneracy handling: the Hessian small_gicp returns names the direction a corridor leaves free, and the
remapping keeps the prediction exactly along the weak directions and the registration along the others."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st
from scipy.stats import special_ortho_group
from scipy.spatial.transform import Rotation

from urbansg.lidar.degeneracy import hessian_eigen, remap_degenerate
from urbansg.lidar.registration import RegistrationConfig, prepare_scan, register


def corridor(rng: np.random.Generator, n: int = 20_000, recesses: bool = False) -> np.ndarray:
    """Flat ground between two long straight walls along x (optionally with 0.6 m deep doorway recesses every
    5 m, which fix x as real facades do)."""
    g = np.column_stack([rng.uniform(-40, 40, n // 2), rng.uniform(-6, 6, n // 2), rng.normal(0, 0.01, n // 2)])
    x = rng.uniform(-40, 40, n // 2)
    depth = 0.6 * (np.floor(x / 2.5) % 2) if recesses else 0.0
    side = np.where(rng.random(n // 2) < 0.5, -1.0, 1.0)
    w = np.column_stack([x, side * (6.0 + depth), rng.uniform(0, 8, n // 2)])
    return np.vstack([g, w])


def _weakest(points: np.ndarray, rng: np.random.Generator):
    config = RegistrationConfig(voxel_size=0.5, num_neighbors=20, num_threads=1)
    target = prepare_scan(points + rng.normal(0, 0.01, points.shape), config)
    source = prepare_scan(points + rng.normal(0, 0.01, points.shape), config)
    result = register(target, source, np.eye(4), config, fitness_gate=None)
    values, vectors = hessian_eigen(result.hessian, result.num_inliers)
    return values, vectors


def test_the_weakest_hessian_direction_of_a_corridor_is_travel_along_it():
    rng = np.random.default_rng(0)
    values, vectors = _weakest(corridor(rng), rng)
    assert abs(vectors[3, 0]) > 0.99  # [wx, wy, wz, tx, ty, tz]: translation along x
    assert values[0] < 1.0 < 10.0 < values[1]  # far below the default threshold (10), the next one far above
    facades, _ = _weakest(corridor(rng, recesses=True), rng)
    assert facades[0] > 10.0  # recessed doorways fix the travel: nothing is degenerate any more


def _random_pose(rng):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-50, 50, 3)
    return T


def _log(T):
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_weak=st.integers(0, 3))
def test_remapping_keeps_the_prediction_exactly_along_weak_directions(seed, n_weak):
    rng = np.random.default_rng(seed)
    V = special_ortho_group.rvs(6, random_state=rng)
    values = np.concatenate([rng.uniform(0.01, 5.0, n_weak), rng.uniform(20.0, 1e4, 6 - n_weak)])
    inliers = int(rng.integers(100, 10_000))
    hessian = inliers * V @ np.diag(values) @ V.T
    xi = np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 0.5, 3)])  # one frame's correction
    correction = np.eye(4)
    correction[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    correction[:3, 3] = xi[3:]
    T_pred = _random_pose(rng)
    out = remap_degenerate(T_pred, T_pred @ correction, hessian, inliers, min_eigenvalue=10.0)
    kept = _log(np.linalg.inv(T_pred) @ out.T)
    weak, strong = V[:, :n_weak], V[:, n_weak:]
    assert out.degenerate_directions == n_weak
    np.testing.assert_allclose(weak.T @ kept, 0.0, atol=1e-9)
    np.testing.assert_allclose(strong.T @ kept, strong.T @ xi, atol=1e-9)
    assert np.isclose(out.min_eigenvalue, values.min())


def test_remapping_is_off_at_a_zero_threshold():
    rng = np.random.default_rng(3)
    T_pred, T_reg = _random_pose(rng), _random_pose(rng)
    out = remap_degenerate(T_pred, T_reg, np.diag([1e-6] * 6), 100, min_eigenvalue=0.0)
    np.testing.assert_array_equal(out.T, T_reg)
    assert out.degenerate_directions == 0
