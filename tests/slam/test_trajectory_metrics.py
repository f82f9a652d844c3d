"""ATE cross-checked against evo; the KITTI relative error against an analytic case."""
from __future__ import annotations

import numpy as np
import pytest

from slam.metrics import ate_rmse, kitti_relative_error
from urbansg.core.geometry import pose_from_xy_yaw


def _trajectory(n=200, seed=0, turn=0.05):
    rng = np.random.default_rng(seed)
    poses, T = [], np.eye(4)
    for _ in range(n):
        T = T @ pose_from_xy_yaw(2.0, 0.0, rng.normal(0, turn))
        poses.append(T.copy())
    return poses


def test_ate_matches_evo():
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D

    gt = _trajectory()
    rng = np.random.default_rng(1)
    offset = pose_from_xy_yaw(300.0, -40.0, 1.1)
    est = [offset @ T @ pose_from_xy_yaw(*rng.normal(0, 0.5, 2), 0.0) for T in gt]
    stamps = np.arange(len(gt), dtype=float)
    traj_ref, traj_est = PoseTrajectory3D(poses_se3=gt, timestamps=stamps), PoseTrajectory3D(poses_se3=est, timestamps=stamps)
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est)
    traj_est.align(traj_ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    expected = ape.get_statistic(metrics.StatisticsType.rmse)
    ours = ate_rmse(np.array([T[:3, 3] for T in est]), np.array([T[:3, 3] for T in gt]))
    assert ours == pytest.approx(expected, rel=1e-6)
    assert ours > 0.3  # not trivially zero


def test_kitti_relative_error_of_a_scaled_trajectory_is_the_scale_error():
    gt = _trajectory(400, turn=0.0)  # straight 2 m steps: every segment is exactly L long
    est = []
    for T in gt:
        S = T.copy()
        S[:3, 3] *= 1.02  # 2 % too long, rotations exact
        est.append(S)
    err = kitti_relative_error(est, gt)
    assert err.segments > 100
    assert err.translation_pct == pytest.approx(2.0, rel=1e-6)
    assert err.rotation_deg_per_km == pytest.approx(0.0, abs=1e-6)
    assert kitti_relative_error(gt, gt).translation_pct == pytest.approx(0.0, abs=1e-9)
