"""LiDAR odometry: scan-to-keyframe GICP (small_gicp) with a constant-velocity initial guess.

Each scan is prepared once (covariances, k-d tree); when it becomes the registration target the
prepared scan is reused. The target is replaced every ``target_distance_m`` / ``target_angle_rad``
/ ``target_interval_s`` (REFERENCE odometry keyframes 4 m / 0.15 rad / 3 s; zeros = scan-to-scan).

With ``target = "local_map"`` every accepted scan is inserted into a Gaussian voxel map (VGICP,
voxels unused for ``local_map_horizon`` scans expire) and each new scan is registered to that map.

Registration grid: the preprocessed 0.2 m voxels are averaged again on ``voxel_size_m`` (0.5 m)
before covariances and GICP: 3-4x fewer points (covariances and every GICP iteration cost in proportion).
The keyframe scan sent to the server stays at 0.2 m.

Two ways the odometry used to lose track, and what catches them (``python -m bench.odometry`` measures both):
- *Lost in a sharp turn*: the yaw rate jumps and the constant-velocity guess lands outside the 1 m
  correspondence gate; GICP settles in a wrong minimum with few inliers. A registration whose inlier ratio
  falls below ``lost_inlier_fraction`` of the recent median is retried wide (``wide_voxel_m`` grid,
  ``wide_correspondence_m`` gate, then refined on the registration grid); the better of the two is kept.
- *Slipping in a street canyon*: nothing constrains the travel along the street, the Hessian's weakest
  eigenvalue collapses and the estimate is pulled towards zero motion. Along directions weaker than
  ``degenerate_eigenvalue`` the constant-velocity prediction is kept (lidar/degeneracy.py).

Failure path: a result that did not converge, has too few inliers, or lands implausibly far from the
prediction is rejected; the frame takes the constant-velocity prediction and is flagged
(``OdometryResult.ok = False``). After ``retarget_after_failures`` failures in a row the current scan
becomes the target so the odometry can recover instead of chasing a target it no longer overlaps.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np
import small_gicp

from urbansg.core.agent_config import OdometryConfig
from agent.preprocess import voxel_means
from urbansg.lidar.degeneracy import remap_degenerate
from urbansg.lidar.registration import (PreparedScan, RegistrationConfig, RegistrationResult, prepare_downsampled, register,
                                register_to_voxel_map)
from urbansg.core.geometry import inverse, orthonormalized, rotation_angle, translation_norm


_WARMUP_FRAMES = 5  # accepted registrations before the constant-velocity prediction is trusted along weak directions


@dataclass(frozen=True)
class OdometryResult:
    T_odom_lidar: np.ndarray  # 4x4 float64 pose of this scan in the odometry frame
    ok: bool  # False: registration rejected, the pose is the constant-velocity prediction
    reason: str  # "" when ok; "too_few_points", "not_converged", "few_inliers", "implausible_jump"
    iterations: int
    inlier_ratio: float
    correction_m: float  # distance between the prediction and the accepted result
    retargeted: bool  # this scan became the registration target
    wide_retry: bool = False  # the first registration lost track and the wide retry was kept
    degenerate_directions: int = 0  # Hessian directions that kept the prediction (street canyon)
    min_eigenvalue: float = float("nan")  # weakest Hessian eigenvalue per inlier


def registration_config(config: OdometryConfig, voxel_size: float) -> RegistrationConfig:
    return RegistrationConfig(voxel_size=voxel_size, num_neighbors=config.num_neighbors,
                              max_correspondence_distance=config.max_correspondence_m,
                              max_iterations=config.max_iterations, num_threads=config.num_threads,
                              registration_type=config.registration_type, vgicp_voxel_size=config.vgicp_voxel_m)


@dataclass
class _Target:
    """The registration target: its prepared scan, pose, time, and (lazily) its coarse version for wide retries."""
    scan: PreparedScan
    T_odom_target: np.ndarray
    stamp: float
    coarse: PreparedScan | None = None


class LidarOdometry:
    """Feed voxel-downsampled scans in order with ``update``."""

    def __init__(self, config: OdometryConfig = OdometryConfig(), voxel_size: float = 0.2) -> None:
        self.config = config
        self.reg = registration_config(config, voxel_size)
        self.wide_reg = replace(self.reg, max_correspondence_distance=config.wide_correspondence_m)
        self._target: _Target | None = None
        self._T_prev: np.ndarray | None = None
        self._delta = np.eye(4)  # last inter-frame motion, in the previous scan's frame
        self._failures = 0
        self._local_map: small_gicp.GaussianVoxelMap | None = None
        self._inlier_ratios: deque[float] = deque(maxlen=20)  # of accepted frames: what "normal" looks like
        self._accepted = 0  # registrations accepted so far

    def predict(self) -> np.ndarray:
        """Constant-velocity prediction of the next pose."""
        return np.eye(4) if self._T_prev is None else self._T_prev @ self._delta

    def registration_points(self, voxels: np.ndarray) -> np.ndarray:
        """The points GICP registers: ``voxels`` on the coarser registration grid (as given when it is off)."""
        if self.config.voxel_size_m <= self.reg.voxel_size or len(voxels) == 0:
            return voxels
        return voxel_means(np.asarray(voxels)[:, :3], self.config.voxel_size_m)[0]

    def update(self, voxels: np.ndarray, stamp: float, tree: small_gicp.KdTree | None = None) -> OdometryResult:
        """``voxels``: the preprocessed scan; ``tree``: a k-d tree over exactly those points, reused when
        they are registered as they are (``voxel_size_m`` 0)."""
        T_pred = self.predict()
        points = self.registration_points(voxels)
        try:
            source = prepare_downsampled(points, self.reg, tree if points is voxels else None)
        except ValueError:
            return self._finish(T_pred, None, stamp, "too_few_points", 0, 0.0, 0.0)
        if self._target is None:  # the first scan defines the odometry frame
            return self._finish(T_pred, source, stamp, "", 0, 1.0, 0.0, ok=True)
        T_new, result = self._register(source, T_pred, self.reg)
        retry = self._wide_retry(voxels, source, T_pred) if self._lost(result) else None
        wide = retry is not None and retry[1].inlier_ratio > result.inlier_ratio
        if wide:
            T_new, result = retry
        reason = self._reject_reason(result, inverse(T_pred) @ T_new)
        if reason:
            return self._finish(T_pred, source, stamp, reason, result.iterations, result.inlier_ratio, 0.0)
        # the prediction carries information only once a velocity has been measured
        threshold = self.config.degenerate_eigenvalue if self._accepted >= _WARMUP_FRAMES else 0.0
        fused = remap_degenerate(T_pred, T_new, result.hessian, result.num_inliers, threshold)
        self._inlier_ratios.append(result.inlier_ratio)
        self._accepted += 1
        return self._finish(fused.T, source, stamp, "", result.iterations, result.inlier_ratio,
                            translation_norm(inverse(T_pred) @ fused.T), ok=True, wide_retry=wide,
                            degenerate_directions=fused.degenerate_directions, min_eigenvalue=fused.min_eigenvalue)

    def _register(self, source: PreparedScan, T_guess: np.ndarray, reg: RegistrationConfig,
                  target: PreparedScan | None = None) -> tuple[np.ndarray, RegistrationResult]:
        """(T_odom_lidar, result) of ``source`` against the target (or ``target``, a version of it) from a guess."""
        if self.config.target == "local_map":
            result = register_to_voxel_map(self._local_map, source, T_guess, reg)
            return result.T_target_source, result
        t = self._target
        result = register(target or t.scan, source, inverse(t.T_odom_target) @ T_guess, reg, fitness_gate=None)
        return t.T_odom_target @ result.T_target_source, result

    def _lost(self, result: RegistrationResult) -> bool:
        """Not converged, or far fewer inliers than the recent frames had."""
        if not result.converged:
            return True
        typical = float(np.median(self._inlier_ratios)) if self._inlier_ratios else 1.0
        return result.inlier_ratio < self.config.lost_inlier_fraction * typical

    def _wide_retry(self, voxels: np.ndarray, source: PreparedScan,
                    T_pred: np.ndarray) -> tuple[np.ndarray, RegistrationResult] | None:
        """Coarse grid and wide gate from the prediction (a wide basin), then the usual registration from there
        (None: the retry is off, or its coarse stage failed)."""
        if self.config.wide_correspondence_m <= 0:
            return None
        try:
            coarse_source = prepare_downsampled(voxel_means(np.asarray(voxels)[:, :3], self.config.wide_voxel_m)[0],
                                                self.wide_reg)
            coarse_target = None
            if self.config.target != "local_map":
                if self._target.coarse is None:
                    self._target.coarse = prepare_downsampled(
                        voxel_means(self._target.scan.points, self.config.wide_voxel_m)[0], self.wide_reg)
                coarse_target = self._target.coarse
        except ValueError:
            return None
        T_coarse, coarse = self._register(coarse_source, T_pred, self.wide_reg, coarse_target)
        if not coarse.converged:
            return None
        return self._register(source, T_coarse, self.reg)

    def _reject_reason(self, result: RegistrationResult, correction: np.ndarray) -> str:
        c = self.config
        if not result.converged:
            return "not_converged"
        if result.inlier_ratio < c.min_inlier_ratio:
            return "few_inliers"
        if translation_norm(correction) > c.max_correction_m or rotation_angle(correction) > c.max_correction_rad:
            return "implausible_jump"
        return ""

    def _finish(self, T: np.ndarray, source: PreparedScan | None, stamp: float, reason: str, iterations: int,
                inlier_ratio: float, correction: float, ok: bool = False, **diagnostics) -> OdometryResult:
        T = orthonormalized(T)
        self._failures = 0 if ok else self._failures + 1
        retarget = source is not None and (self._target is None or (ok and self._needs_new_target(T, stamp))
                                           or self._failures >= self.config.retarget_after_failures)
        if retarget:
            self._target = _Target(source, T.copy(), stamp)
            self._failures = 0
        if self.config.target == "local_map" and source is not None and (ok or retarget):
            self._insert_into_local_map(source, T)
        if self._T_prev is not None:
            self._delta = inverse(self._T_prev) @ T
        self._T_prev = T.copy()
        return OdometryResult(T.copy(), ok, reason, iterations, inlier_ratio, correction, bool(retarget), **diagnostics)

    def _insert_into_local_map(self, source: PreparedScan, T_odom_lidar: np.ndarray) -> None:
        if self._local_map is None:
            self._local_map = small_gicp.GaussianVoxelMap(self.config.vgicp_voxel_m)
            self._local_map.set_lru(horizon=self.config.local_map_horizon, clear_cycle=10)
        self._local_map.insert(source.cloud, T_odom_lidar)

    def _needs_new_target(self, T_odom_lidar: np.ndarray, stamp: float) -> bool:
        c = self.config
        motion = inverse(self._target.T_odom_target) @ T_odom_lidar
        return (translation_norm(motion) >= c.target_distance_m or rotation_angle(motion) >= c.target_angle_rad
                or (c.target_interval_s > 0 and stamp - self._target.stamp >= c.target_interval_s))
