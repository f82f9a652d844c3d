"""KITTI odometry sequence (with SemanticKITTI labels when present) as a FrameSource.

Layout: velodyne/NNNNNN.bin (float32 x y z reflectance), labels/NNNNNN.label (uint32),
image_2/NNNNNN.png, calib.txt (P0..P3, maybe Tr), Tr_velo_to_cam.txt (``Tr:`` 3x4), times.txt,
poses.txt (3x4 camera-0 poses). Ground truth is re-expressed with the first LiDAR frame as world:
T_world_lidar(i) = Tr^-1 @ P(i) @ Tr.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from urbansg.sources.base import CameraFrame, CameraIntrinsics, DatasetError, Frame


def read_calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, values = line.split(":", 1)
        nums = [float(v) for v in values.split()]
        if len(nums) == 12:
            out[key.strip()] = np.array(nums).reshape(3, 4)
    return out


def to_4x4(m34: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3] = m34
    return T


class KittiSequence:
    def __init__(self, path: str | Path, agent_id: str | None = None, camera: str = "image_2") -> None:
        self.path = Path(path)
        self.scans = sorted((self.path / "velodyne").glob("*.bin"))
        if not self.scans:
            raise DatasetError(f"{self.path}: no velodyne/*.bin scans")
        self.name = f"kitti:{self.path.name}"
        self.agent_id = agent_id or f"kitti_{self.path.name}"
        calib = read_calib(self.path / "calib.txt") if (self.path / "calib.txt").exists() else {}
        if (self.path / "Tr_velo_to_cam.txt").exists():
            calib.update(read_calib(self.path / "Tr_velo_to_cam.txt"))
        if "Tr" not in calib:
            raise DatasetError(f"{self.path}: no Tr (LiDAR to camera 0) in calib.txt or Tr_velo_to_cam.txt")
        self.T_cam0_lidar = to_4x4(calib["Tr"])
        self.camera_dir = self.path / camera
        self.camera_id = camera
        self.camera = self._camera(calib, "P" + camera.split("_")[-1])
        times = self.path / "times.txt"
        self.stamps = np.loadtxt(times, ndmin=1) if times.exists() else np.arange(len(self.scans)) * 0.1
        poses = self.path / "poses.txt"
        self.gt = self._poses(np.loadtxt(poses, ndmin=2)) if poses.exists() else None

    def _camera(self, calib: dict, key: str) -> tuple[CameraIntrinsics, np.ndarray] | None:
        if key not in calib:
            return None
        P = calib[key]
        K = P[:, :3]
        T_cam_cam0 = np.eye(4)
        T_cam_cam0[:3, 3] = np.linalg.solve(K, P[:, 3])  # rectified: P = K [I | t]
        first = next(iter(sorted(self.camera_dir.glob("*.png"))), None)
        h, w = cv2.imread(str(first)).shape[:2] if first is not None else (370, 1226)
        intr = CameraIntrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], int(w), int(h))
        return intr, np.linalg.inv(T_cam_cam0 @ self.T_cam0_lidar)

    def _poses(self, rows: np.ndarray) -> np.ndarray:
        T_lidar_cam0 = np.linalg.inv(self.T_cam0_lidar)
        return np.array([T_lidar_cam0 @ to_4x4(r.reshape(3, 4)) @ self.T_cam0_lidar for r in rows])

    def __len__(self) -> int:
        return len(self.scans)

    def frame(self, i: int) -> Frame:
        scan = self.scans[i]
        points = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
        label_file = self.path / "labels" / (scan.stem + ".label")
        labels = np.fromfile(label_file, dtype=np.uint32) if label_file.exists() else None
        if labels is not None and len(labels) != len(points):
            raise DatasetError(f"{label_file}: {len(labels)} labels for {len(points)} points")
        cams = ()
        if self.camera is not None:
            img_file = self.camera_dir / (scan.stem + ".png")
            img = cv2.imread(str(img_file)) if img_file.exists() else None
            image = cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img is not None else None
            cams = (CameraFrame(self.camera_id, self.camera[0], self.camera[1], image, None, None),)
        gt = self.gt[i] if self.gt is not None and i < len(self.gt) else None
        stamp = float(self.stamps[i]) if i < len(self.stamps) else i * 0.1
        return Frame(self.agent_id, i, stamp, points, labels, cams, None, gt)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)
