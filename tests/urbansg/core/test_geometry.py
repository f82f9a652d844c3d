"""urbansg.core.geometry against independent oracles (scipy.spatial.transform.Rotation, np.linalg.inv, least squares)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from urbansg.core.geometry import (inverse, matrix_from_tq, orthonormalized, pose_error, pose_from_xy_yaw, rotation_angle,
                              rotation_error, transform_points, translation_norm, umeyama_ground_plane, umeyama_rigid,
                              yaw_from_quaternion, yaw_quaternion)

unit = st.floats(-1.0, 1.0, allow_nan=False)
quaternions_xyzw = st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 1e-3)
translations = st.tuples(*[st.floats(-1e3, 1e3, allow_nan=False)] * 3)
yaws = st.floats(-10.0, 10.0, allow_nan=False)
seeds = st.integers(0, 2**32 - 1)
SETTINGS = settings(max_examples=200, deadline=None)


def _pose(q_xyzw, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q_xyzw).as_matrix()
    T[:3, 3] = t
    return T


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@SETTINGS
@given(quaternions_xyzw, translations)
def test_rotation_angle_is_scipys_magnitude(q, t):
    T = _pose(q, t)
    expected = Rotation.from_quat(q).magnitude()
    assert rotation_angle(T) == pytest.approx(expected, abs=1e-7)
    assert rotation_angle(T[:3, :3]) == rotation_angle(T)  # a 3x3 rotation works as well
    assert 0.0 <= rotation_angle(T) <= math.pi


@SETTINGS
@given(quaternions_xyzw, translations)
def test_inverse_undoes_the_transform(q, t):
    T = _pose(q, t)
    np.testing.assert_allclose(inverse(T) @ T, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(T @ inverse(T), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(inverse(T), np.linalg.inv(T), atol=1e-9)


@SETTINGS
@given(quaternions_xyzw, translations, quaternions_xyzw, translations)
def test_pose_error_is_the_relative_transform_s_size(qa, ta, qb, tb):
    A, B = _pose(qa, ta), _pose(qb, tb)
    t_err, r_err = pose_error(A, B)
    assert t_err == pytest.approx(np.linalg.norm((np.linalg.inv(A) @ B)[:3, 3]), abs=1e-8)
    assert r_err == pytest.approx((Rotation.from_quat(qa).inv() * Rotation.from_quat(qb)).magnitude(), abs=1e-7)
    assert pose_error(A, A) == pytest.approx((0.0, 0.0), abs=1e-7)
    assert translation_norm(B) == pytest.approx(np.linalg.norm(tb))


@SETTINGS
@given(quaternions_xyzw, translations, seeds)
def test_transform_points_is_rotate_then_translate(q, t, seed):
    xyz = np.random.default_rng(seed).normal(0, 50, (20, 4))  # extra columns (intensity) are ignored
    got = transform_points(_pose(q, t), xyz)
    np.testing.assert_allclose(got, Rotation.from_quat(q).apply(xyz[:, :3]) + t, atol=1e-8)


@SETTINGS
@given(quaternions_xyzw, translations, seeds)
def test_orthonormalized_projects_a_drifted_rotation_back_onto_so3(q, t, seed):
    T = _pose(q, t)
    drifted = T.copy()
    drifted[:3, :3] += np.random.default_rng(seed).normal(0, 1e-6, (3, 3))
    fixed = orthonormalized(drifted)
    assert rotation_error(fixed[:3, :3]) < 1e-12
    np.testing.assert_allclose(fixed, T, atol=1e-5)
    np.testing.assert_allclose(orthonormalized(T), T, atol=1e-12)


@SETTINGS
@given(quaternions_xyzw, translations)
def test_tq_round_trip_matches_scipy(q, t):
    x, y, z, w = np.asarray(q) / np.linalg.norm(q)
    np.testing.assert_allclose(matrix_from_tq(t, (w, x, y, z)), _pose(q, t), atol=1e-12)


@SETTINGS
@given(yaws)
def test_yaw_quaternion_round_trips_and_is_scipys(yaw):
    q = yaw_quaternion(yaw)
    assert abs(_wrap(yaw_from_quaternion(q) - yaw)) < 1e-9
    assert -math.pi <= yaw_from_quaternion(q) <= math.pi
    x, y, z, w = Rotation.from_euler("z", yaw).as_quat()
    assert abs(np.dot(q, (w, x, y, z))) == pytest.approx(1.0, abs=1e-12)  # the same rotation (q or -q)


@SETTINGS
@given(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), yaws, st.floats(-1e2, 1e2))
def test_pose_from_xy_yaw_is_scipys_rotation_about_z(x, y, yaw, z):
    T = pose_from_xy_yaw(x, y, yaw, z)
    np.testing.assert_allclose(T[:3, :3], Rotation.from_euler("z", yaw).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], (x, y, z))
    np.testing.assert_array_equal(T[3], (0, 0, 0, 1))
    x_axis_yaw = math.atan2(T[1, 0], T[0, 0])
    assert abs(_wrap(x_axis_yaw - yaw)) < 1e-9
    w, qx, qy, qz = yaw_quaternion(yaw)
    np.testing.assert_allclose(matrix_from_tq((x, y, z), (w, qx, qy, qz)), T, atol=1e-12)


@SETTINGS
@given(yaws, st.floats(-1.4, 1.4), st.floats(-3.0, 3.0), st.floats(0.1, 10.0))
def test_yaw_from_quaternion_is_the_heading_of_the_rotated_x_axis(yaw, pitch, roll, scale):
    """Any rotation (intrinsic z-y'-x'' yaw, pitch, roll), any quaternion length: the yaw scipy reads back."""
    R = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    x, y, z, w = R.as_quat()
    expected = R.as_euler("ZYX")[0]
    got = yaw_from_quaternion((scale * w, scale * x, scale * y, scale * z))
    assert abs(_wrap(got - expected)) < 1e-9
    m = R.as_matrix()
    assert abs(_wrap(got - math.atan2(m[1, 0], m[0, 0]))) < 1e-9


@SETTINGS
@given(quaternions_xyzw, translations, seeds)
def test_umeyama_rigid_recovers_a_known_transform(q, t, seed):
    src = np.random.default_rng(seed).normal(0, 10, (30, 3))
    T = _pose(q, t)
    np.testing.assert_allclose(umeyama_rigid(src, transform_points(T, src)), T, atol=1e-7)


@SETTINGS
@given(yaws, translations, seeds)
def test_umeyama_ground_plane_recovers_a_known_yaw_and_translation(yaw, t, seed):
    rng = np.random.default_rng(seed)
    src = np.column_stack([rng.uniform(-50, 50, 30), rng.uniform(-50, 50, 30), rng.normal(0, 0.1, 30)])
    T = pose_from_xy_yaw(*t[:2], yaw, t[2])
    np.testing.assert_allclose(umeyama_ground_plane(src, transform_points(T, src)), T, atol=1e-7)


def test_umeyama_ground_plane_is_well_posed_on_a_straight_drive():
    T = pose_from_xy_yaw(12.0, -7.0, 2.5, z=0.4)
    line = np.column_stack([np.arange(20.0), np.zeros(20), np.zeros(20)])
    np.testing.assert_allclose(umeyama_ground_plane(line, transform_points(T, line)), T, atol=1e-9)


@SETTINGS
@given(quaternions_xyzw, translations, seeds)
def test_umeyama_fits_are_least_squares_optima_over_their_own_families(q, t, seed):
    """With noise, neither fit can be beaten by a nearby transform of its family (rigid: any; ground plane: yaw
    about z and a translation); the ground-plane fit never tilts, so the rigid one fits at least as well."""
    rng = np.random.default_rng(seed)
    src = rng.normal(0, 10, (40, 3))
    dst = transform_points(_pose(q, t), src) + rng.normal(0, 0.5, (40, 3))
    cost = lambda T: float(np.sum((transform_points(T, src) - dst) ** 2))
    rigid, ground = umeyama_rigid(src, dst), umeyama_ground_plane(src, dst)
    assert rotation_error(rigid[:3, :3]) < 1e-9 and np.linalg.det(rigid[:3, :3]) > 0
    np.testing.assert_allclose(ground[2, :3], (0, 0, 1), atol=1e-12)
    assert cost(rigid) <= cost(ground) * (1 + 1e-9) + 1e-9
    for _ in range(5):
        d = rng.normal(0, 1e-3, 6)
        nudge = np.eye(4)
        nudge[:3, :3] = Rotation.from_rotvec(d[:3]).as_matrix()
        nudge[:3, 3] = d[3:]
        assert cost(rigid) <= cost(nudge @ rigid) * (1 + 1e-9) + 1e-9
        assert cost(ground) <= cost(pose_from_xy_yaw(d[3], d[4], d[0], d[5]) @ ground) * (1 + 1e-9) + 1e-9


def test_yaw_conventions_agree_across_helpers():
    """Counter-clockwise from x towards y, quaternions scalar first: a quarter turn maps x onto y."""
    T = pose_from_xy_yaw(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(transform_points(T, np.array([[1.0, 0.0, 0.0]])), [[0.0, 1.0, 0.0]], atol=1e-12)
    assert yaw_quaternion(math.pi / 2) == pytest.approx((math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)))
    assert yaw_from_quaternion((0.0, 0.0, 0.0, 1.0)) == pytest.approx(math.pi)
