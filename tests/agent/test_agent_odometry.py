"""LiDAR odometry: real KITTI frames against the provided poses (evo), a failure path that keeps
the constant-velocity prediction. (Drift on a simulated drive: test_agent_pipeline.py.)"""
from __future__ import annotations

import numpy as np
import pytest
from evo.core import metrics
from evo.core.trajectory import PosePath3D
from scipy.spatial.transform import Rotation

from agent.config import OdometryConfig
from agent.odometry import LidarOdometry
from agent.preprocess import preprocess


def kitti_ground_truth_in_lidar(folder) -> list[np.ndarray]:
    """poses.txt holds camera-0 poses; re-express them as LiDAR poses relative to the first scan."""
    Tr = np.eye(4)
    for line in (folder / "Tr_velo_to_cam.txt").read_text().splitlines():
        if line.startswith("Tr:"):
            Tr[:3] = np.array(line.split()[1:], float).reshape(3, 4)
    poses = []
    for row in np.loadtxt(folder / "poses.txt", ndmin=2):
        P = np.eye(4)
        P[:3] = row.reshape(3, 4)
        poses.append(np.linalg.inv(Tr) @ P @ Tr)
    return [np.linalg.inv(poses[0]) @ P for P in poses]


def run_odometry(scans, stamps, config=OdometryConfig()):
    odometry = LidarOdometry(config)
    results = []
    for points, stamp in zip(scans, stamps):
        scan = preprocess(points)
        results.append(odometry.update(scan.voxels, stamp, scan.tree))
    return results


@pytest.mark.parametrize("sequence", ["07", "09"])
def test_kitti_odometry_matches_the_provided_poses(shared_data, sequence):
    folder = shared_data / "kitti_mini" / sequence
    scans = [np.fromfile(f, np.float32).reshape(-1, 4) for f in sorted((folder / "velodyne").glob("*.bin"))]
    stamps = np.loadtxt(folder / "times.txt")
    results = run_odometry(scans, stamps)
    assert all(r.ok for r in results)
    gt = kitti_ground_truth_in_lidar(folder)[: len(scans)]
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((PosePath3D(poses_se3=gt), PosePath3D(poses_se3=[r.T_odom_lidar for r in results])))
    last_error = float(np.linalg.norm(gt[-1][:3, 3] - results[-1].T_odom_lidar[:3, 3]))
    print(f"KITTI {sequence}: travelled {np.linalg.norm(gt[-1][:3, 3]):.2f} m, last-frame error {100 * last_error:.1f} cm, "
          f"APE max {100 * ape.get_statistic(metrics.StatisticsType.max):.1f} cm")
    assert last_error < 0.10
    assert np.linalg.norm(gt[-1][:3, 3]) > 0.5  # the vehicle moved: the comparison means something


def street(rng: np.random.Generator, n: int = 15_000) -> np.ndarray:
    """Ground, two walls with texture, poles, a cross wall: structure in every direction."""
    g = np.column_stack([rng.uniform(-40, 40, n // 2), rng.uniform(-10, 10, n // 2), rng.normal(-1.8, 0.01, n // 2)])
    x = rng.uniform(-40, 40, n // 4)
    w = np.column_stack([x, np.where(rng.random(n // 4) < 0.5, -10.0, 10.0) + 0.4 * np.sin(x), rng.uniform(-1.8, 6, n // 4)])
    k = n - len(g) - len(w)
    p = np.column_stack([rng.choice(np.arange(-35, 36, 6.0), k) + rng.normal(0, 0.1, k),
                         rng.choice([-7.0, 6.0], k) + rng.normal(0, 0.1, k), rng.uniform(-1.8, 3, k)])
    return np.vstack([g, w, p])


def test_a_bad_frame_takes_the_constant_velocity_prediction_and_is_flagged():
    rng = np.random.default_rng(4)
    world = street(rng)
    step = np.eye(4)
    step[:3, :3] = Rotation.from_euler("z", 0.01).as_matrix()
    step[:3, 3] = (0.8, 0.05, 0.0)
    poses = [np.linalg.matrix_power(step, i) for i in range(9)]  # T_world_lidar, constant velocity
    scans = []
    for i, T in enumerate(poses):
        local = (world - T[:3, 3]) @ T[:3, :3]
        scans.append(np.column_stack([local + rng.normal(0, 0.01, local.shape), np.zeros(len(local))]).astype(np.float32))
    scans[5] = np.column_stack([rng.uniform(-50, 50, (3000, 3)), np.zeros(3000)]).astype(np.float32)  # garbage
    scans[6] = scans[6][:8]  # far too few points to register
    results = run_odometry(scans, np.arange(9) * 0.1)
    assert [r.ok for r in results] == [True] * 5 + [False, False, True, True]
    assert results[6].reason == "too_few_points"
    assert results[5].reason in ("not_converged", "few_inliers", "implausible_jump")
    for i in (5, 6, 8):  # the flagged frames sit on the prediction, which is the truth here
        assert np.linalg.norm(results[i].T_odom_lidar[:3, 3] - poses[i][:3, 3]) < 0.05, i


def test_vgicp_local_map_and_scan_to_scan_modes_also_track_kitti(shared_data):
    folder = shared_data / "kitti_mini" / "07"
    scans = [np.fromfile(f, np.float32).reshape(-1, 4) for f in sorted((folder / "velodyne").glob("*.bin"))][:6]
    gt = kitti_ground_truth_in_lidar(folder)[len(scans) - 1]
    for config in (OdometryConfig(registration_type="VGICP"), OdometryConfig(target="local_map"),
                   OdometryConfig(target_distance_m=0, target_angle_rad=0, target_interval_s=0)):
        last = run_odometry(scans, np.arange(len(scans)) * 0.1, config)[-1]
        assert np.linalg.norm(last.T_odom_lidar[:3, 3] - gt[:3, 3]) < 0.10, config
    assert np.linalg.norm(gt[:3, 3]) > 0.3
