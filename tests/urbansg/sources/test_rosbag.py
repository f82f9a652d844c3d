"""Issue 17, item 4 (part): ROS bags in (``bag:PATH?topic=``): sensor_msgs/PointCloud2 from a ROS 1 bag, ROS 2 bags
in sqlite3 and MCAP storage (written here with rosbags) and a standalone .mcap (written with mcap-ros2-support); bad
bags in one line."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from helpers import synthetic_keyframe, write_pointcloud_bag
from urbansg.sources.base import DatasetError
from urbansg.sources.spec import open_dataset

pytest.importorskip("rosbags", reason="rosbags is installed by make setup (the [ros] extra)")


def _scans(n=4):
    rng = np.random.default_rng(5)
    return [synthetic_keyframe(rng, 3000) for _ in range(n)], 1.7e9 + 0.1 * np.arange(n) + 0.012345


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap", "mcap-file"])
def test_pointclouds_read_back_from_every_kind_of_bag(tmp_path, kind):
    if kind == "mcap-file":
        pytest.importorskip("mcap_ros2", reason="mcap-ros2-support is installed by make setup (the [ros] extra)")
    scans, stamps = _scans()
    name = {"ros1": "drive.bag", "mcap-file": "drive.mcap"}.get(kind, "drive")
    path = write_pointcloud_bag(tmp_path / name, scans, stamps, ros1=kind == "ros1", storage=kind)
    source = open_dataset(f"bag:{path}?topic=/points")
    frames = list(source)
    assert len(source) == len(frames) == len(scans)
    for frame, scan, stamp in zip(frames, scans, stamps):
        np.testing.assert_array_equal(frame.points, scan)
        assert abs(frame.stamp - stamp) < 1e-6 and frame.cameras == ()
    assert len(list(open_dataset(f"bag:{path}"))) == len(scans)  # the one PointCloud2 topic, unnamed


def test_a_cloud_without_intensity_gets_zero(tmp_path):
    scans, stamps = _scans(2)
    path = write_pointcloud_bag(tmp_path / "drive", scans, stamps, fields="xyz")
    frames = list(open_dataset(f"bag:{path}"))
    np.testing.assert_array_equal(frames[0].points[:, :3], scans[0][:, :3])
    assert not frames[0].points[:, 3].any()


@pytest.mark.parametrize("damage, message", [
    ("topic", "no PointCloud2 topic '/lidar'"), ("fields", "without field(s) z"), ("file", "not a readable ROS bag"),
    ("mcap", "not a readable MCAP file")])
def test_bad_bags_are_one_line(tmp_path, damage, message):
    scans, stamps = _scans(2)
    if damage in ("file", "mcap"):
        spec = tmp_path / ("broken.bag" if damage == "file" else "broken.mcap")
        spec.write_text("not a bag\n")
        spec = f"bag:{spec}"
    else:
        path = write_pointcloud_bag(tmp_path / "drive", scans, stamps, fields="xyi" if damage == "fields" else "xyzi")
        spec = f"bag:{path}?topic=/lidar" if damage == "topic" else f"bag:{path}"
    with pytest.raises(DatasetError, match=message.replace("(", r"\(").replace(")", r"\)")):
        list(open_dataset(spec))
    done = subprocess.run([sys.executable, "-m", "urbansg.cli", "agent", "--agent-id", "a1", "--dry-run",
                           "--no-progress", "--dataset", spec], capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "Traceback" not in done.stderr and message in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def _camera_bag(tmp_path, ros1=False, tf=True, image_offsets=(0.004, 0.2)):
    """Two clouds; images 4 ms after the first and 200 ms after the second (too far: no camera for it)."""
    from scipy.spatial.transform import Rotation

    from helpers import write_camera_bag

    scans, stamps = _scans(2)
    rng = np.random.default_rng(8)
    images = [rng.integers(0, 255, (12, 16, 3), dtype=np.uint8) for _ in stamps]
    K = np.array([[20.0, 0, 8.0], [0, 21.0, 6.0], [0, 0, 1]])
    T_lidar_base, T_base_camera = np.eye(4), np.eye(4)
    T_lidar_base[:3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    T_lidar_base[:3, 3] = (0.5, 0.0, -1.2)
    T_base_camera[:3, :3] = Rotation.from_euler("xyz", (-90, 0, -90), degrees=True).as_matrix()  # optical frame
    T_base_camera[:3, 3] = (1.0, 0.1, 1.5)
    chain = [("base", "lidar", np.linalg.inv(T_lidar_base)), ("base", "camera", T_base_camera)] if tf else []
    path = write_camera_bag(tmp_path / ("drive.bag" if ros1 else "drive"), scans, stamps, images,
                            [s + d for s, d in zip(stamps, image_offsets)], K=K, tf_chain=chain, ros1=ros1)
    return path, images, K, T_lidar_base @ T_base_camera


@pytest.mark.parametrize("ros1", [False, True])
def test_a_camera_comes_with_the_cloud_nearest_in_time(tmp_path, ros1):
    path, images, K, T_lidar_camera = _camera_bag(tmp_path, ros1)
    frames = list(open_dataset(f"bag:{path}?topic=/points&image=/cam/image&camera_info=/cam/info"))
    assert len(frames) == 2 and len(frames[0].cameras) == 1 and frames[1].cameras == ()  # 200 ms off: no view
    camera = frames[0].cameras[0]
    np.testing.assert_array_equal(camera.image, images[0][:, :, ::-1])  # written bgr8, read as RGB
    i = camera.intrinsics
    assert (i.fx, i.fy, i.cx, i.cy, i.width, i.height) == (20.0, 21.0, 8.0, 6.0, 16, 12)
    np.testing.assert_allclose(camera.T_lidar_camera, T_lidar_camera, atol=1e-9)  # two tf hops, one inverted


def test_a_camera_without_its_transform_or_topic_is_one_line(tmp_path):
    path, *_ = _camera_bag(tmp_path, tf=False)
    with pytest.raises(DatasetError, match="no transform from 'lidar' to 'camera' in /tf_static"):
        list(open_dataset(f"bag:{path}?topic=/points&image=/cam/image&camera_info=/cam/info"))
    with pytest.raises(DatasetError, match="no CameraInfo topic '/cam/other'"):
        open_dataset(f"bag:{path}?topic=/points&image=/cam/image&camera_info=/cam/other")
    with pytest.raises(DatasetError, match="needs both image= and camera_info="):
        open_dataset(f"bag:{path}?topic=/points&image=/cam/image")
