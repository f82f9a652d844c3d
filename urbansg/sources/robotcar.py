"""Oxford Radar RobotCar layout as a FrameSource (tested only on files the tests write in this layout).

<root>/velodyne_left.timestamps      "<unix us> <chunk>" per line (also velodyne_right)
<root>/velodyne_left/<us>.bin         float32, 4 x N: all x, then y, z, intensity (SDK load_velodyne_binary)
<root>/velodyne_left/<us>.png         raw: rows 0-31 intensity, 32-95 ranges (uint16 LE, 2 mm), 96-97 azimuth
                                      (uint16, 0.01 deg), 98-105 approximate timestamps (int64)
<root>/gt/radar_odometry.csv          source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw,... : the
                                      source radar frame in the destination frame; chained here
<root>/extrinsics/<sensor>.txt        "x y z roll pitch yaw" of the sensor in the vehicle frame (identity if absent)
<root>/models/<camera>.txt            row 0: fx fy cx cy; rows 1-4: G_camera_image (SDK camera model)
"""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from urbansg.sources.base import CameraFrame, CameraIntrinsics, DatasetError, Frame
from urbansg.core.geometry import pose_from_xy_yaw

HDL32E_ELEVATIONS = np.array([-0.1862, -0.1628, -0.1396, -0.1164, -0.0930, -0.0698, -0.0466, -0.0232, 0.0, 0.0232,
                              0.0466, 0.0698, 0.0930, 0.1164, 0.1396, 0.1628, 0.1862, 0.2094, 0.2327, 0.2560, 0.2793,
                              0.3025, 0.3259, 0.3491, 0.3723, 0.3957, 0.4189, 0.4421, 0.4655, 0.4887, 0.5119, 0.5353])
RANGE_RESOLUTION_M = 0.002
BASE_TO_FIRE_HEIGHT_M = 0.090805
MIN_RANGE_M = 1.0
CAMERA_SIZES = {"stereo": (1280, 960), "mono": (1024, 1024)}


def load_velodyne_bin(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(4, -1).T.copy()


def load_velodyne_png(path: Path) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if raw is None or raw.shape[0] < 106:
        raise DatasetError(f"{path}: not a raw RobotCar Velodyne image")
    intensity = raw[:32].astype(np.float32)
    ranges = np.ascontiguousarray(raw[32:96].T).view(np.uint16).T * RANGE_RESOLUTION_M  # (32, N)
    azimuth = np.ascontiguousarray(raw[96:98].T).view(np.uint16).T.astype(np.float64) * (2 * np.pi / 36000)  # (1, N)
    valid = ranges > MIN_RANGE_M
    elev = HDL32E_ELEVATIONS[:, None]
    xy = np.cos(elev) * ranges
    x, y = np.sin(azimuth) * xy, -np.cos(azimuth) * xy
    z = np.sin(elev) * ranges - BASE_TO_FIRE_HEIGHT_M
    return np.column_stack([x[valid], y[valid], z[valid], intensity[valid]]).astype(np.float32)


def xyzrpy_to_T(x, y, z, roll, pitch, yaw) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


def read_radar_odometry(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps_us, T_world_radar) by chaining relative poses; world = first destination frame."""
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise DatasetError(f"{path}: empty radar odometry")
    missing = {"source_timestamp", "destination_timestamp", "x", "y", "yaw"} - set(rows[0])
    if missing:
        raise DatasetError(f"{path}: missing columns {sorted(missing)}")
    stamps, poses = [int(rows[0]["destination_timestamp"])], [np.eye(4)]
    for r in rows:
        rel = xyzrpy_to_T(float(r["x"]), float(r["y"]), float(r.get("z") or 0), float(r.get("roll") or 0),
                          float(r.get("pitch") or 0), float(r["yaw"]))
        poses.append(poses[-1] @ rel)
        stamps.append(int(r["source_timestamp"]))
    return np.array(stamps, np.int64), np.array(poses)


def interpolate_se2(stamps: np.ndarray, poses: np.ndarray, t: int) -> np.ndarray | None:
    if t < stamps[0] or t > stamps[-1]:
        return None
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    x, y, z = (float(np.interp(t, stamps, poses[:, k, 3])) for k in range(3))
    return pose_from_xy_yaw(x, y, float(np.interp(t, stamps, yaw)), z)


def read_extrinsics(root: Path, sensor: str) -> np.ndarray:
    f = root / "extrinsics" / f"{sensor}.txt"
    return xyzrpy_to_T(*[float(v) for v in f.read_text().split()[:6]]) if f.exists() else np.eye(4)


def read_camera_model(path: Path) -> tuple[CameraIntrinsics, np.ndarray]:
    m = np.loadtxt(path)
    fx, fy, cx, cy = m[0, :4]
    w, h = CAMERA_SIZES["stereo" if "stereo" in path.stem else "mono"]
    return CameraIntrinsics(float(fx), float(fy), float(cx), float(cy), w, h), m[1:5, :4]


class RobotcarSequence:
    def __init__(self, path: str | Path, sensor: str = "velodyne_left", agent_id: str | None = None) -> None:
        self.root = Path(path)
        ts = self.root / f"{sensor}.timestamps"
        if not ts.exists():
            raise DatasetError(f"{self.root}: missing {ts.name}")
        self.stamps_us = np.loadtxt(ts, dtype=np.int64, usecols=[0], ndmin=1)
        self.scan_dir = self.root / sensor
        self.name = f"robotcar:{self.root.name}"
        self.agent_id = agent_id or f"robotcar_{self.root.name}"
        self.T_vehicle_lidar = read_extrinsics(self.root, sensor)
        self.T_vehicle_radar = read_extrinsics(self.root, "radar")
        gt = self.root / "gt" / "radar_odometry.csv"
        self.gt = read_radar_odometry(gt) if gt.exists() else None
        self.cameras = []
        for model in sorted((self.root / "models").glob("*.txt")) if (self.root / "models").exists() else []:
            intr, G_camera_image = read_camera_model(model)
            T_lidar_camera = np.linalg.inv(self.T_vehicle_lidar) @ read_extrinsics(self.root, model.stem) @ G_camera_image
            self.cameras.append(CameraFrame(model.stem, intr, T_lidar_camera))

    def __len__(self) -> int:
        return len(self.stamps_us)

    def _scan(self, stamp: int) -> np.ndarray:
        b, p = self.scan_dir / f"{stamp}.bin", self.scan_dir / f"{stamp}.png"
        if b.exists():
            return load_velodyne_bin(b)
        if p.exists():
            return load_velodyne_png(p)
        raise DatasetError(f"{self.scan_dir}: no scan for timestamp {stamp}")

    def frame(self, i: int) -> Frame:
        stamp = int(self.stamps_us[i])
        gt = None
        if self.gt is not None:
            T_world_radar = interpolate_se2(*self.gt, stamp)
            if T_world_radar is not None:
                gt = T_world_radar @ np.linalg.inv(self.T_vehicle_radar) @ self.T_vehicle_lidar
        return Frame(self.agent_id, i, stamp * 1e-6, self._scan(stamp), None, tuple(self.cameras), None, gt)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)
