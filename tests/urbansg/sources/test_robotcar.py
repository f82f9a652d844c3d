"""Oxford Radar RobotCar loader on files written here in the dataset's layout (no real sample is available)."""
from __future__ import annotations

import numpy as np
import pytest

from urbansg.sources.robotcar import HDL32E_ELEVATIONS, RobotcarSequence
from urbansg.sources.spec import open_dataset


def write_session(root, n=4, raw_png=False):
    import cv2

    rng = np.random.default_rng(0)
    stamps = 1547131046000000 + np.arange(n) * 50000
    (root / "velodyne_left").mkdir(parents=True)
    (root / "velodyne_left.timestamps").write_text("".join(f"{t} 1\n" for t in stamps))
    clouds = []
    for t in stamps:
        if raw_png:
            cols = 12
            ranges = rng.uniform(2, 50, (32, cols))
            r16 = np.round(ranges / 0.002).astype(np.uint16)
            az16 = (np.arange(cols) * 3000).astype(np.uint16)
            img = np.zeros((106, cols), np.uint8)
            img[:32] = rng.integers(1, 255, (32, cols))
            img[32:96] = r16.T.copy().view(np.uint8).T  # each column: 32 little-endian uint16
            img[96:98] = az16[:, None].copy().view(np.uint8).T
            cv2.imwrite(str(root / "velodyne_left" / f"{t}.png"), img)
            clouds.append((r16 * 0.002, az16.astype(np.float64) * 2 * np.pi / 36000, img[:32].copy()))
        else:
            pts = rng.normal(0, 10, (500, 4)).astype(np.float32)
            pts.T.copy().tofile(root / "velodyne_left" / f"{t}.bin")  # SDK layout: 4 x N
            clouds.append(pts)
    (root / "gt").mkdir()
    lines = ["source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw,source_radar_timestamp,destination_radar_timestamp"]
    radar = stamps[0] - 10000 + np.arange(n + 1) * 62500  # 4 Hz-ish radar, covering the lidar stamps
    for a, b in zip(radar[:-1], radar[1:]):
        lines.append(f"{b},{a},1.0,0.0,0.0,0.0,0.0,0.1,{b},{a}")
    (root / "gt" / "radar_odometry.csv").write_text("\n".join(lines) + "\n")
    (root / "models").mkdir()
    (root / "models" / "stereo_wide_left.txt").write_text("400 401 640.5 480.5\n" + "\n".join(" ".join(map(str, r)) for r in np.eye(4)))
    return stamps, radar, clouds


def test_binary_scans_timestamps_and_odometry(tmp_path):
    stamps, radar, clouds = write_session(tmp_path)
    src = open_dataset(f"robotcar:{tmp_path}")
    frames = list(src)
    assert len(frames) == len(src) == 4
    for f, t, pts in zip(frames, stamps, clouds):
        assert np.array_equal(f.points, pts)
        assert f.stamp == pytest.approx(t * 1e-6)
    # independent chaining: each radar step moves 1 m forward and turns 0.1 rad
    yaw, x, y = 0.0, 0.0, 0.0
    poses = [(x, y, yaw)]
    for _ in range(len(radar) - 1):
        x, y, yaw = x + np.cos(yaw), y + np.sin(yaw), yaw + 0.1
        poses.append((x, y, yaw))
    poses = np.array(poses)
    for f, t in zip(frames, stamps):
        expected = [np.interp(t, radar, poses[:, k]) for k in range(3)]
        assert np.allclose(f.gt_T_world_lidar[:2, 3], expected[:2], atol=1e-6)
        assert np.isclose(np.arctan2(f.gt_T_world_lidar[1, 0], f.gt_T_world_lidar[0, 0]), expected[2])
    cam = frames[0].cameras[0]
    assert (cam.intrinsics.fx, cam.intrinsics.cy, cam.intrinsics.width) == (400.0, 480.5, 1280)


def test_raw_png_scans_decode_to_the_written_ranges(tmp_path):
    stamps, _, clouds = write_session(tmp_path, n=2, raw_png=True)
    src = RobotcarSequence(tmp_path)
    ranges, az, inten = clouds[0]
    pts = src.frame(0).points
    elev = HDL32E_ELEVATIONS[:, None]
    x = np.sin(az)[None] * np.cos(elev) * ranges
    z = np.sin(elev) * ranges - 0.090805
    assert len(pts) == ranges.size
    assert np.allclose(np.sort(pts[:, 0]), np.sort(x.ravel()), atol=1e-4)
    assert np.allclose(np.sort(pts[:, 2]), np.sort(z.ravel()), atol=1e-4)
    assert np.allclose(np.sort(pts[:, 3]), np.sort(inten.ravel().astype(np.float32)))
