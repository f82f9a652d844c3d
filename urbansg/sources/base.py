"""The frame interface every source (simulator, KITTI, RobotCar) yields to the agent pipeline.

Poses cross module boundaries as 4x4 float64 arrays named by their frames (``T_world_lidar``
maps lidar coordinates into the world). ``gt_T_world_lidar`` is ground truth for evaluation only.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Protocol, runtime_checkable

import numpy as np

from urbansg.core.errors import UrbansgError


class DatasetError(UrbansgError):
    """A dataset path, spec or file is missing or malformed."""


@dataclass(frozen=True)
class CameraIntrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class CameraFrame:
    camera_id: str
    intrinsics: CameraIntrinsics
    T_lidar_camera: np.ndarray  # 4x4, camera (x right, y down, z forward) in the lidar frame
    image: np.ndarray | None = None  # HxWx3 uint8 when the source has images (KITTI)
    instance_mask: np.ndarray | None = None  # HxW int32, 0 = none (sim only)
    class_mask: np.ndarray | None = None  # HxW int32 SemanticKITTI class (sim only)


@dataclass(frozen=True)
class Detection2D:
    label: str
    score: float
    box_xyxy: tuple[float, float, float, float]
    mask: np.ndarray | None  # HxW bool
    track_id: int | None = None  # tracker instance id (sim detector: dynamic classes only)


@dataclass(frozen=True)
class Frame:
    agent_id: str
    index: int
    stamp: float
    points: np.ndarray  # (N,4) float32 x,y,z,intensity in the lidar frame
    labels: np.ndarray | None  # (N,) uint32 class | instance << 16
    cameras: tuple[CameraFrame, ...]
    detections: dict[str, tuple[Detection2D, ...]] | None
    gt_T_world_lidar: np.ndarray | None  # GROUND TRUTH for evaluation only; agents must not use it


@runtime_checkable
class FrameSource(Protocol):
    name: str

    def __iter__(self) -> Iterator[Frame]: ...

    def __len__(self) -> int: ...


def project_points(points_lidar: np.ndarray, camera: CameraFrame) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N,2) and depth (N,) of lidar-frame points in a camera."""
    T_camera_lidar = np.linalg.inv(camera.T_lidar_camera)
    # a contiguous copy first: a product on the strided (N,4)[:, :3] view misses BLAS (~25x slower)
    xyz = np.ascontiguousarray(np.asarray(points_lidar)[:, :3], dtype=np.float64)
    p = xyz @ T_camera_lidar[:3, :3].T + T_camera_lidar[:3, 3]
    depth = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p[:, :2] / depth[:, None]) * [camera.intrinsics.fx, camera.intrinsics.fy] + [
            camera.intrinsics.cx,
            camera.intrinsics.cy,
        ]
    return uv, depth
