"""Spinning multi-beam LiDAR by ray casting. Default: Velodyne HDL-32E-like.

By default the sweep is taken at one instant. With ``rolling=True`` it is taken as a spinning sensor takes it:
azimuth column j fires at fraction (j + 1) / azimuth_steps of the sweep period, from the sensor pose at that moment
(interpolated between the poses at the sweep's start and end), and its points are reported in the sensor frame
of that moment, without motion compensation, as a driver does. That is the motion distortion real LiDAR
odometry without deskewing lives with (up to 0.8 m at 8 m/s, and the yaw turned in 0.1 s in a corner).
Points are in the sensor frame (x forward, y left, z up). Noise is added along the ray; dropped returns are
removed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from urbansg.core import classes as C
from urbansg.core.classes import pack_labels
from urbansg.sources.sim.raycast import WorldCaster, rotate

# rough diffuse reflectivity per class, so intensity carries some meaning
REFLECTIVITY = {C.ROAD: 0.15, C.SIDEWALK: 0.25, C.BUILDING: 0.4, C.VEGETATION: 0.5, C.TRUNK: 0.3, C.POLE: 0.6,
                C.TRAFFIC_SIGN: 0.95, C.TRAFFIC_LIGHT: 0.5, C.CAR: 0.7, C.MOVING_CAR: 0.7,
                C.MOVING_BICYCLIST: 0.4, C.MOVING_PERSON: 0.35}


@dataclass(frozen=True)
class LidarModel:
    beams: int = 32
    elevation_max_deg: float = 10.67
    elevation_min_deg: float = -30.67
    rate_hz: float = 10.0
    azimuth_steps: int = 2170  # 0.166 deg: 32 x 2170 = 69,440 rays per sweep
    max_range: float = 100.0
    min_range: float = 1.0
    range_noise_std: float = 0.02  # metres, along the ray
    dropout: float = 0.02  # probability a return is lost
    rolling: bool = False  # columns fire over the sweep period from the moving sensor (motion distortion)

    def directions(self) -> np.ndarray:
        """(beams*azimuth_steps, 3) unit rays in the sensor frame, beam-major within each azimuth."""
        elev = np.radians(np.linspace(self.elevation_max_deg, self.elevation_min_deg, self.beams))
        az = np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)
        A, E = np.meshgrid(az, elev, indexing="ij")
        return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)


@dataclass(frozen=True)
class Sweep:
    points: np.ndarray  # (N,4) float32 x y z intensity, sensor frame
    labels: np.ndarray  # (N,) uint32 class | instance << 16


class Lidar:
    def __init__(self, caster: WorldCaster, model: LidarModel = LidarModel()) -> None:
        self.caster = caster
        self.model = model
        self._dirs = model.directions()
        self._dirs32 = self._dirs.astype(np.float32)
        self._refl = np.zeros(256, np.float32)
        for k, v in REFLECTIVITY.items():
            self._refl[k] = v

    def sweep(self, T_world_lidar: np.ndarray, t: float, rng: np.random.Generator,
              T_world_lidar_start: np.ndarray | None = None) -> Sweep:
        """The sweep ending at time ``t`` with the sensor at ``T_world_lidar``; with a rolling model,
        ``T_world_lidar_start`` is the sensor pose one period earlier (default: the same, no motion)."""
        m = self.model
        if m.rolling and T_world_lidar_start is not None:
            origins, dirs_w = self._rolling_rays(T_world_lidar_start, T_world_lidar)
        else:
            origins, dirs_w = T_world_lidar[:3, 3], rotate(self._dirs32, T_world_lidar[:3, :3])
        hits = self.caster.cast(origins, dirs_w, t)
        r = hits.t.astype(np.float64)
        keep = np.isfinite(r) & (r <= m.max_range) & (r >= m.min_range)
        if m.dropout > 0:
            keep &= rng.random(len(r)) >= m.dropout
        idx = np.flatnonzero(keep)
        rk = r[idx]
        if m.range_noise_std > 0:
            rk = rk + rng.normal(0.0, m.range_noise_std, len(idx))
        xyz = self._dirs[idx] * rk[:, None]
        sem = hits.semantic[idx]
        intensity = np.clip(self._refl[np.clip(sem, 0, 255)] * (0.3 + 0.7 * hits.cos_incidence[idx]), 0, 1)
        points = np.column_stack([xyz, intensity]).astype(np.float32)
        return Sweep(points, pack_labels(sem, hits.instance[idx]))

    def _rolling_rays(self, T_start: np.ndarray, T_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-ray world origins and directions: column j from the pose at fraction (j + 1) / steps of the way
        from ``T_start`` to ``T_end`` (translation linear, rotation along the geodesic)."""
        from scipy.spatial.transform import Rotation

        m = self.model
        f = (np.arange(m.azimuth_steps) + 1.0) / m.azimuth_steps
        turn = Rotation.from_matrix(T_start[:3, :3].T @ T_end[:3, :3]).as_rotvec()
        R_cols = (Rotation.from_matrix(T_start[:3, :3]) * Rotation.from_rotvec(f[:, None] * turn)).as_matrix()
        dirs = self._dirs.reshape(m.azimuth_steps, m.beams, 3)  # beam-major within each azimuth
        dirs_w = np.einsum("cij,cbj->cbi", R_cols, dirs).reshape(-1, 3).astype(np.float32)
        origins = T_start[:3, 3] + f[:, None] * (T_end[:3, 3] - T_start[:3, 3])
        return np.repeat(origins, m.beams, axis=0), dirs_w
