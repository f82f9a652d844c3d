"""Pinhole cameras around the vehicle; per-pixel instance and class masks by ray casting (no images)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datasets.base import CameraIntrinsics
from sim.raycast import WorldCaster

# camera axes (x right, y down, z forward) expressed in the vehicle frame (x forward, y left, z up)
R_VEHICLE_CAMERA_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraModel:
    camera_id: str
    intrinsics: CameraIntrinsics
    T_vehicle_camera: np.ndarray
    max_range: float = 150.0

    def ray_directions(self) -> np.ndarray:
        """(H*W,3) unit rays through pixel centres, camera frame, row-major."""
        k = self.intrinsics
        u, v = np.meshgrid(np.arange(k.width) + 0.5, np.arange(k.height) + 0.5)
        d = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1).reshape(-1, 3)
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def pinhole(width: int, height: int, hfov_deg: float) -> CameraIntrinsics:
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return CameraIntrinsics(fx=f, fy=f, cx=width / 2, cy=height / 2, width=width, height=height)


def surround_rig(width: int = 640, height: int = 360, hfov_deg: float = 90.0, mount_height: float = 1.6,
                 n_cameras: int = 4) -> tuple[CameraModel, ...]:
    """Cameras evenly spaced in yaw (front first), 90 degrees each by default: full surround."""
    names = {0: "front", 90: "left", 180: "rear", 270: "right"}
    out = []
    for i in range(n_cameras):
        yaw_deg = round(i * 360 / n_cameras)
        yaw = np.radians(yaw_deg)
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        T = np.eye(4)
        T[:3, :3] = Rz @ R_VEHICLE_CAMERA_FORWARD
        T[:3, 3] = Rz @ np.array([1.0, 0.0, 0.0]) + [0.0, 0.0, mount_height]
        out.append(CameraModel(names.get(yaw_deg, f"cam{yaw_deg:03d}"), pinhole(width, height, hfov_deg), T))
    return tuple(out)


@dataclass(frozen=True)
class Masks:
    instance: np.ndarray  # (H,W) int32, 0 = no object (road, ground, sky)
    semantic: np.ndarray  # (H,W) int32 SemanticKITTI class, 0 = sky / beyond range
    depth: np.ndarray  # (H,W) float32 metres along the ray, inf = nothing


class MaskRenderer:
    def __init__(self, caster: WorldCaster, camera: CameraModel) -> None:
        self.caster = caster
        self.camera = camera
        self._dirs = camera.ray_directions()

    def render(self, T_world_camera: np.ndarray, t: float) -> Masks:
        k = self.camera.intrinsics
        dirs_w = self._dirs @ T_world_camera[:3, :3].T
        hits = self.caster.cast(T_world_camera[:3, 3], dirs_w, t)
        valid = hits.t <= self.camera.max_range
        shape = (k.height, k.width)
        instance = np.where(valid, hits.instance, 0).astype(np.int32).reshape(shape)
        semantic = np.where(valid, hits.semantic, 0).astype(np.int32).reshape(shape)
        depth = np.where(valid, hits.t, np.inf).astype(np.float32).reshape(shape)
        return Masks(instance, semantic, depth)
