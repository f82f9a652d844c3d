"""Pose-graph keyframe selection by travelled distance, rotation and (optionally) time."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from urbansg.core.agent_config import KeyframeConfig
from urbansg.core.geometry import inverse, rotation_angle, translation_norm


@dataclass(frozen=True)
class Keyframe:
    seq: int  # per-agent keyframe number (0, 1, 2, ...)
    frame_index: int  # index of the source frame
    stamp: float  # source time (seconds; the streaming layer maps it to epoch time)
    T_odom_keyframe: np.ndarray  # 4x4 float64
    points: np.ndarray  # (N,4) float32 x y z intensity, downsampled, keyframe (LiDAR) frame
    labels: np.ndarray | None  # (N,) uint32 class | instance << 16, or None


class KeyframeSelector:
    def __init__(self, config: KeyframeConfig = KeyframeConfig()) -> None:
        self.config = config
        self._last: tuple[np.ndarray, float] | None = None
        self.count = 0

    def is_keyframe(self, T_odom_lidar: np.ndarray, stamp: float) -> bool:
        """True for the first pose and whenever a threshold is crossed since the last keyframe."""
        if self._last is None:
            return True
        T_last, t_last = self._last
        motion = inverse(T_last) @ T_odom_lidar
        c = self.config
        return (translation_norm(motion) >= c.distance_m or rotation_angle(motion) >= c.angle_rad
                or (c.interval_s > 0 and stamp - t_last >= c.interval_s))

    def accept(self, T_odom_lidar: np.ndarray, stamp: float) -> int:
        """Record a keyframe at this pose; returns its seq."""
        self._last = (np.array(T_odom_lidar, dtype=np.float64), float(stamp))
        self.count += 1
        return self.count - 1
