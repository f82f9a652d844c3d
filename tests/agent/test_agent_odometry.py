"""LiDAR odometry: real KITTI frames against the provided poses (evo), a failure path that keeps
the constant-velocity prediction. (Drift on a simulated drive: test_agent_pipeline.py.)"""
from __future__ import annotations

import numpy as np
import pytest
from evo.core import metrics
from evo.core.trajectory import PosePath3D
from scipy.spatial.transform import Rotation

from urbansg.core.agent_config import OdometryConfig
from agent.odometry import LidarOdometry
from agent.preprocess import preprocess
from urbansg.sources.spec import build_simulation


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


def canyon_scan(rng: np.random.Generator, x: float, recess_until: float = 0.0, n: int = 12_000) -> np.ndarray:
    """What a LiDAR at world (x, 0, 1.8) sees in a straight street canyon: walls at y = +-6 sampled afresh,
    with 1 m deep doorway recesses every 5 m (their side faces fix the travel) only where world x <
    ``recess_until``, and ground rings at fixed ranges around the sensor - the pattern that moves with the
    LiDAR and pulls scan matching towards zero motion."""
    wx = x + rng.uniform(-30, 30, n // 2)
    recessed = (wx < recess_until) & (np.floor(wx / 2.5) % 2 == 1)
    side = np.where(rng.random(n // 2) < 0.5, -1.0, 1.0)
    walls = np.column_stack([wx - x, side * (6.0 + recessed), rng.uniform(-1.8, 6.0, n // 2)])
    edges = np.arange(np.ceil((x - 30) / 2.5) * 2.5, min(x + 30, recess_until), 2.5)  # recess side faces
    k = len(edges) * 60
    faces = np.column_stack([np.repeat(edges, 60) - x, np.where(rng.random(k) < 0.5, -1.0, 1.0) *
                             rng.uniform(6.0, 7.0, k), rng.uniform(-1.8, 6.0, k)])
    radius = rng.choice(np.arange(3.0, 30.0, 0.8), n // 2)
    azimuth = rng.uniform(0, 2 * np.pi, n // 2)
    ground = np.column_stack([radius * np.cos(azimuth), radius * np.sin(azimuth), np.full(n // 2, -1.8)])
    ground = ground[np.abs(ground[:, 1]) < 6.0]
    points = np.vstack([walls, faces, ground])
    points += rng.normal(0, 0.01, points.shape)
    return np.column_stack([points, np.zeros(len(points))]).astype(np.float32)


def test_in_a_street_canyon_the_odometry_keeps_the_predicted_travel_instead_of_stopping():
    rng = np.random.default_rng(5)
    step, frames = 0.8, 90  # 8 m/s; the last recess is out of range from frame ~50 on
    scans = [canyon_scan(rng, step * k, recess_until=10.0) for k in range(frames)]
    stamps = np.arange(frames) * 0.1
    results = run_odometry(scans, stamps)
    previous = run_odometry(scans, stamps, OdometryConfig(degenerate_eigenvalue=0.0, wide_correspondence_m=0.0))
    travelled = step * (frames - 1)
    error = abs(results[-1].T_odom_lidar[0, 3] - travelled)
    previous_error = abs(previous[-1].T_odom_lidar[0, 3] - travelled)
    print(f"canyon: {travelled:.1f} m travelled, end error {error:.2f} m (without degeneracy handling "
          f"{previous_error:.2f} m)")
    accepted = [r for r in results[55:] if r.ok]  # (GICP may not converge along a free direction: flagged)
    assert len(accepted) >= 20 and all(r.degenerate_directions > 0 for r in accepted)  # recognised ...
    assert error < 0.8  # ... and the travel kept (1.1 %)
    assert previous_error > 3 * error  # what the remapping buys (the ring pattern pulls towards zero)


def test_a_turn_taken_at_full_speed_is_recovered_by_the_wide_retry():
    """The simulated city of the demo, driven without slowing for the corner: the yaw rate jumps from 2 to 110
    degrees/s within one frame, the constant-velocity guess lands outside the 1 m gate and the plain
    registration settles in wrong minima (flagged or not) for the rest of the turn."""
    sim = build_simulation("sim:procedural?blocks=3&seed=14&agents=1&frames=250&speed=8&corner_accel=1000",
                           cameras=0)
    frames = [sim.frame(0, k) for k in range(85, 112)]  # straight, the turn (frames 96-103), straight
    gt = [np.linalg.inv(frames[0].gt_T_world_lidar) @ f.gt_T_world_lidar for f in frames]
    scans, stamps = [f.points for f in frames], [f.stamp for f in frames]
    results = run_odometry(scans, stamps)
    without = run_odometry(scans, stamps, OdometryConfig(wide_correspondence_m=0.0))
    error = np.linalg.norm(results[-1].T_odom_lidar[:3, 3] - gt[-1][:3, 3])
    error_without = np.linalg.norm(without[-1].T_odom_lidar[:3, 3] - gt[-1][:3, 3])
    print(f"full-speed turn: end error {error:.2f} m with the wide retry ({sum(r.wide_retry for r in results)} used), "
          f"{error_without:.2f} m without")
    assert any(r.wide_retry for r in results[11:19]) and all(r.ok for r in results)
    assert error < 0.15
    assert error_without > 1.0
