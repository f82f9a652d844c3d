from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from urbansg.sources.base import DatasetError, FrameSource
from urbansg.sources.spec import open_agents, open_dataset, parse_spec
from urbansg.sources.tum import read_tum, write_tum


def test_spec_strings():
    assert parse_spec("sim:procedural?seed=3&agents=2").options == {"seed": 3, "agents": 2}
    s = parse_spec("sim:osm:/a/b.osm?seed=1&trajectory=x.tum&trajectory=y.tum")
    assert (s.kind, s.path, s.options["trajectories"]) == ("sim-osm", "/a/b.osm", ["x.tum", "y.tum"])
    assert parse_spec("kitti:/data/07").path == "/data/07"
    for bad in ("sim:mars", "kitti:", "sim:procedural?colour=3", "nuscenes:/x", "kitti:/x?seed=1"):
        with pytest.raises(DatasetError):
            parse_spec(bad)


def test_sim_spec_opens_one_source_per_agent():
    opts = dict(frames=2, cameras=0)
    agents = open_agents("sim:procedural?seed=3&agents=3&blocks=2", **opts)
    assert len(agents) == 3 and all(isinstance(a, FrameSource) for a in agents)
    assert agents[0].sim is agents[2].sim  # one world, one traffic for all agents
    one = open_dataset("sim:procedural?seed=3&agents=3&blocks=2", agent=1, **opts)
    frames = list(one)
    assert len(frames) == len(one) == 2 and frames[0].agent_id == "agent1"
    assert frames[0].points.dtype == np.float32 and frames[0].points.shape[1] == 4
    assert frames[0].detections is None and frames[0].cameras == ()
    with pytest.raises(DatasetError):
        open_dataset("sim:procedural?seed=3&agents=3&blocks=2", agent=5, **opts)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-10, 10),
                          st.floats(-np.pi, np.pi)), min_size=1, max_size=5))
def test_tum_round_trip(tmp_path_factory, rows):
    path = tmp_path_factory.mktemp("tum") / "t.tum"
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for T, (x, y, z, yaw) in zip(poses, rows):
        T[:3, :3] = Rotation.from_euler("zyx", [yaw, 0.3, -0.2]).as_matrix()
        T[:3, 3] = [x, y, z]
    stamps = 1797430000.123456789 + np.arange(len(rows)) * 0.1000001  # stamps need every digit
    write_tum(path, stamps, poses)
    back = read_tum(path)
    assert np.array_equal(back.stamps, stamps) and np.array_equal(back.poses[:, :3, 3], poses[:, :3, 3])  # exact
    assert np.allclose(back.poses, poses, atol=1e-12)


def test_kitti_trajectory_files_read_back_exactly_with_evo(tmp_path):
    """The KITTI writer (3x4 rows + FILE.times.txt) read by evo, an independent reader: the same doubles."""
    from evo.tools import file_interface

    from urbansg.sources.tum import write_kitti, write_trajectory

    rng = np.random.default_rng(4)
    poses = np.tile(np.eye(4), (6, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 1, (6, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 100, (6, 3))
    stamps = 1.7e9 + np.cumsum(rng.uniform(0.05, 0.15, 6))
    times = write_kitti(tmp_path / "a.kitti", stamps, poses)
    back = file_interface.read_kitti_poses_file(str(tmp_path / "a.kitti"))
    np.testing.assert_array_equal(np.array(back.poses_se3), poses)
    np.testing.assert_array_equal(np.loadtxt(times), stamps)
    with pytest.raises(ValueError, match="tum, kitti"):
        write_trajectory(tmp_path / "b.txt", stamps, poses, "g2o")


def test_the_agent_writes_its_odometry_as_kiss_icp_does(tmp_path, shared_data):
    import subprocess
    import sys

    from evo.tools import file_interface

    out = tmp_path / "odom.kitti"
    done = subprocess.run([sys.executable, "-m", "urbansg.cli", "agent", "--agent-id", "car1", "--dry-run",
                           "--dataset", f"kitti:{shared_data / 'kitti_mini' / '07'}", "--max-frames", "5",
                           "--no-progress", "--trajectory-out", str(out), "--trajectory-format", "kitti"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    poses = np.array(file_interface.read_kitti_poses_file(str(out)).poses_se3)
    assert len(poses) == 5 and len(np.loadtxt(out.with_name("odom.times.txt"))) == 5
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)  # the odometry frame is the first scan's
    gt = open_dataset(f"kitti:{shared_data / 'kitti_mini' / '07'}").gt[:5]  # KITTI's own poses, first scan as world
    moved = np.linalg.norm(gt[-1][:3, 3] - gt[0][:3, 3])
    assert moved > 0.2 and abs(np.linalg.norm(poses[-1][:3, 3]) - moved) < 0.05
