"""The KITTI loader against the real files in the shared data folder."""
from __future__ import annotations

import numpy as np
import pytest

from urbansg.sources.base import project_points
from urbansg.sources.spec import open_dataset


def parse_matrix(path, key):
    for line in path.read_text().splitlines():
        if line.startswith(key + ":"):
            return np.array([float(v) for v in line.split()[1:]]).reshape(3, 4)
    raise KeyError(key)


@pytest.mark.parametrize("seq", ["07", "09"])
def test_points_labels_and_camera_projection(shared_data, seq):
    root = shared_data / "kitti_mini" / seq
    src = open_dataset(f"kitti:{root}")
    assert len(src) == 10
    P2 = parse_matrix(root / "calib.txt", "P2")
    Tr = np.vstack([parse_matrix(root / "Tr_velo_to_cam.txt", "Tr"), [0, 0, 0, 1]])
    for i, frame in enumerate(src):
        raw = np.fromfile(root / "velodyne" / f"{i:06d}.bin", np.float32).reshape(-1, 4)
        assert np.array_equal(frame.points, raw)
        assert len(frame.labels) == len(frame.points) == (root / "labels" / f"{i:06d}.label").stat().st_size // 4
        if i % 5:
            continue
        cam = frame.cameras[0]
        assert cam.image.shape == (cam.intrinsics.height, cam.intrinsics.width, 3)
        sem = frame.labels & 0xFFFF
        obj = frame.points[np.isin(sem, [10, 80])]
        uv, depth = project_points(obj, cam)
        # independent oracle: KITTI's own P2 @ Tr on homogeneous points
        h = (P2 @ Tr @ np.column_stack([obj[:, :3], np.ones(len(obj))]).T).T
        front = depth > 1.0
        assert np.allclose(uv[front], h[front, :2] / h[front, 2:], atol=1e-3)
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < cam.intrinsics.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.intrinsics.height)
        assert inside.sum() > 50  # labelled cars and poles are in view of image_2
    first = next(iter(src))
    assert np.allclose(first.gt_T_world_lidar, np.eye(4), atol=1e-6)
    last = src.frame(9).gt_T_world_lidar
    assert 0.0 < np.linalg.norm(last[:3, 3]) < 20.0
    assert last[0, 3] > abs(last[1, 3])  # the car drives forward: along LiDAR x


def test_missing_folder_is_a_clear_error(tmp_path):
    from urbansg.sources.base import DatasetError

    with pytest.raises(DatasetError, match="velodyne"):
        open_dataset(f"kitti:{tmp_path}")
