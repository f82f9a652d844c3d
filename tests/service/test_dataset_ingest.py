"""Issue 17, item 4 (part): a folder of .bin / .pcd / .ply scans and a ROS 2 bag of PointCloud2 streamed by the agent
through a real server."""
from __future__ import annotations

import numpy as np
import pytest

from helpers import TOKENS, synthetic_keyframe, write_pointcloud_bag, write_scan_folder


def _stream(address: str, spec: str):
    from agent.service import stream_agent

    report = stream_agent(address, "a1", TOKENS["a1"], spec, time_offset_s=0.0)
    assert report.flushed and report.client.rejected == []
    return report


def test_a_folder_streams_through_a_real_server(tmp_path, start_server):
    pytest.importorskip("open3d", reason="Open3D is installed by make setup (the [sim] extra)")
    folder, scans, _ = write_scan_folder(tmp_path / "drive")
    srv, address = start_server()
    report = _stream(address, f"folder:{folder}")
    assert report.summary.frames == len(scans)
    assert srv.store.keyframe_counts()["a1"] == report.summary.keyframes >= 1


def test_a_ros2_bag_streams_through_a_real_server(tmp_path, start_server):
    pytest.importorskip("rosbags", reason="rosbags is installed by make setup (the [ros] extra)")
    rng = np.random.default_rng(8)
    scans = [synthetic_keyframe(rng, 3000) for _ in range(5)]
    stamps = 1.7e9 + 0.1 * np.arange(5)
    bag = write_pointcloud_bag(tmp_path / "drive", scans, stamps, storage="mcap")
    srv, address = start_server()
    report = _stream(address, f"bag:{bag}?topic=/points")
    assert report.summary.frames == len(scans)
    assert srv.store.keyframe_counts()["a1"] == report.summary.keyframes >= 1
    assert abs(srv.store.get_keyframe("a1", 0).stamp - stamps[0]) < 1e-6  # the bag's own header stamp
