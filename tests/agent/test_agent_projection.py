"""Projection of detections onto LiDAR points, on a synthetic scene whose membership is known."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from urbansg.core.agent_config import ProjectionConfig
from agent.projection import observe, oriented_box, project_cloud
from urbansg.sources.base import CameraFrame, CameraIntrinsics, Detection2D

INTRINSICS = CameraIntrinsics(fx=400.0, fy=400.0, cx=320.0, cy=180.0, width=640, height=360)


def forward_camera() -> CameraFrame:
    """Camera at the LiDAR origin looking along +x (camera z = lidar x, camera x = -lidar y)."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return CameraFrame("front", INTRINSICS, T)


def scene(rng):
    """A 1x1x2 m box at 10 m, a wall at 20 m behind it, a stray point at 4 m in front of it."""
    obj = np.column_stack([rng.uniform(9.5, 10.5, 3000), rng.uniform(-0.5, 0.5, 3000), rng.uniform(-1, 1, 3000)])
    wall = np.column_stack([np.full(6000, 20.0), rng.uniform(-4, 4, 6000), rng.uniform(-2, 2, 6000)])
    stray = np.array([[4.0, 0.1, 0.1]])
    xyz = np.vstack([obj, wall, stray])
    is_object = np.zeros(len(xyz), bool)
    is_object[:3000] = True
    return xyz, is_object


def pixels(xyz, camera):
    uvz = (xyz @ np.linalg.inv(camera.T_lidar_camera)[:3, :3].T) @ camera.intrinsics.K.T
    return uvz[:, :2] / uvz[:, 2:3]


def test_mask_detection_recovers_exactly_the_object_points():
    rng = np.random.default_rng(0)
    xyz, is_object = scene(rng)
    camera = forward_camera()
    uv = pixels(xyz[is_object], camera)
    (u0, v0), (u1, v1) = uv.min(axis=0) - 15, uv.max(axis=0) + 15  # a loose mask: the wall shows through
    mask = np.zeros((360, 640), bool)
    mask[int(v0):int(v1), int(u0):int(u1)] = True
    det = Detection2D("tree", 0.8, (u0, v0, u1, v1), mask)
    obs = observe(det, project_cloud(xyz, camera), xyz)
    assert set(obs.point_index) == set(np.flatnonzero(is_object))
    assert obs.kind == "tree" and obs.role.value == "static"
    np.testing.assert_allclose(obs.aabb_min, xyz[is_object].min(axis=0), atol=1e-5)
    np.testing.assert_allclose(obs.aabb_max, xyz[is_object].max(axis=0), atol=1e-5)
    assert obs.n_candidates > len(obs.point_index)  # wall and stray points were candidates


def test_box_only_detection_takes_the_median_from_the_box_core():
    rng = np.random.default_rng(1)
    xyz, is_object = scene(rng)
    camera = forward_camera()
    uv = pixels(xyz[is_object], camera)
    (u0, v0), (u1, v1) = uv.min(axis=0) - 30, uv.max(axis=0) + 30  # wall points outnumber object points
    det = Detection2D("car", 0.9, (u0, v0, u1, v1), None)
    obs = observe(det, project_cloud(xyz, camera), xyz)
    inside = np.isin(np.arange(len(xyz)), obs.point_index)
    assert inside[is_object].mean() > 0.99 and not inside[~is_object].any()


def test_too_few_points_gives_no_observation():
    camera = forward_camera()
    xyz = np.array([[10.0, 0.0, 0.0], [10.0, 0.1, 0.0]])
    det = Detection2D("car", 0.9, (0.0, 0.0, 640.0, 360.0), None)
    assert observe(det, project_cloud(xyz, camera), xyz, ProjectionConfig(min_points=5)) is None


@settings(max_examples=30, deadline=None)
@given(yaw=st.floats(-1.5, 1.5), length=st.floats(1.0, 5.0), width=st.floats(0.5, 2.0))
def test_oriented_box_of_a_sampled_rectangle(yaw, length, width):
    rng = np.random.default_rng(0)
    local = np.column_stack([rng.uniform(-length / 2, length / 2, 2000), rng.uniform(-width / 2, width / 2, 2000),
                             rng.uniform(0, 1.5, 2000)])
    local[:4, :2] = [[-length / 2, -width / 2], [length / 2, -width / 2], [length / 2, width / 2], [-length / 2, width / 2]]
    xyz = local @ Rotation.from_euler("z", yaw).as_matrix().T + [5.0, -3.0, 0.0]
    center, size, box_yaw = oriented_box(xyz)
    np.testing.assert_allclose(center[:2], (5.0, -3.0), atol=1e-3)
    assert sorted(size[:2]) == sorted(np.round([length, width], 6)) or np.allclose(sorted(size[:2]), sorted([length, width]), atol=1e-3)
    axis = np.array([np.cos(box_yaw), np.sin(box_yaw)])  # the side of length size[0]
    true_axis = np.array([np.cos(yaw), np.sin(yaw)])
    expected = length if abs(axis @ true_axis) > 0.7 else width
    assert abs(size[0] - expected) < 1e-3
