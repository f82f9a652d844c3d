"""The compatible extensions of lidar.registration: VGICP against a voxel map, preparing already
downsampled points (optionally with a reused k-d tree), skipping the fitness pass."""
from __future__ import annotations

import math

import numpy as np
import small_gicp
from scipy.spatial.transform import Rotation

from urbansg.lidar.registration import RegistrationConfig, prepare_downsampled, prepare_scan, register
from test_registration import street, transform


def offset_pair(rng):
    target = street(rng)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.08).as_matrix()
    T[:3, 3] = (0.7, -0.4, 0.05)
    source = transform(target, np.linalg.inv(T)) + rng.normal(0, 0.01, target.shape)
    return target, source, T


def error_of(T_true, T_est):
    E = np.linalg.inv(T_true) @ T_est
    return np.linalg.norm(E[:3, 3]), Rotation.from_matrix(E[:3, :3]).magnitude()


def test_vgicp_recovers_a_known_offset():
    target, source, T = offset_pair(np.random.default_rng(5))
    config = RegistrationConfig(registration_type="VGICP", vgicp_voxel_size=1.0)
    prepared = prepare_scan(target, config)
    result = register(prepared, prepare_scan(source, config), config=config)
    assert result.converged
    t_err, r_err = error_of(T, result.T_target_source)
    assert t_err < 0.05 and r_err < np.radians(0.5)
    assert prepared.voxel_map(1.0) is prepared.voxel_map(1.0)  # built once, reused


def test_prepare_downsampled_keeps_the_points_and_registers_like_prepare_scan():
    target, source, T = offset_pair(np.random.default_rng(6))
    config = RegistrationConfig(voxel_size=0.25)
    down_t = np.asarray(small_gicp.voxelgrid_sampling(target, 0.25).points())[:, :3]
    down_s = np.asarray(small_gicp.voxelgrid_sampling(source, 0.25).points())[:, :3]
    tree = small_gicp.KdTree(down_t, num_threads=1)
    prepared_t = prepare_downsampled(down_t, config, tree=tree)
    np.testing.assert_array_equal(prepared_t.points, down_t)
    result = register(prepared_t, prepare_downsampled(down_s, config), config=config, fitness_gate=None)
    t_err, r_err = error_of(T, result.T_target_source)
    assert result.converged and t_err < 0.05 and r_err < np.radians(0.5)
    assert math.isnan(result.fitness)
    gated = register(prepared_t, prepare_downsampled(down_s, config), config=config)
    assert gated.fitness < 0.05
