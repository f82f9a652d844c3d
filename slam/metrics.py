"""Trajectory errors: ATE after a rigid (Umeyama) alignment, and KITTI-style relative errors."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from urbansg.core.geometry import inverse, pose_error, transform_points, umeyama_rigid


def ate_rmse(est_xyz: np.ndarray, gt_xyz: np.ndarray, align: bool = True) -> float:
    """Root-mean-square position error (m), after rigidly aligning the estimate to the ground truth."""
    est = np.asarray(est_xyz, dtype=np.float64)
    gt = np.asarray(gt_xyz, dtype=np.float64)
    if align:
        est = transform_points(umeyama_rigid(est, gt), est)
    return float(np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=1))))


@dataclass(frozen=True)
class RelativeError:
    translation_pct: float  # mean over segments of translation error / segment length, in %
    rotation_deg_per_km: float
    segments: int


def kitti_relative_error(est: list[np.ndarray], gt: list[np.ndarray],
                         lengths=(100.0, 200.0, 300.0, 400.0), step: int = 1) -> RelativeError:
    """KITTI odometry metric: for each start pose and segment length L (along the ground truth), the
    error of the relative pose over the segment, divided by L; averaged over all segments."""
    gt_xyz = np.array([T[:3, 3] for T in gt])
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt_xyz, axis=0), axis=1))])
    t_err, r_err = [], []
    for i in range(0, len(gt), step):
        for L in lengths:
            j = int(np.searchsorted(dist, dist[i] + L))
            if j >= len(gt):
                continue
            t, angle = pose_error(inverse(gt[i]) @ gt[j], inverse(est[i]) @ est[j])
            t_err.append(t / L)
            r_err.append(np.degrees(angle) / L)
    if not t_err:
        return RelativeError(float("nan"), float("nan"), 0)
    return RelativeError(100 * float(np.mean(t_err)), 1000 * float(np.mean(r_err)), len(t_err))
