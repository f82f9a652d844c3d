"""Degeneracy-aware fusion of a registration with a motion prediction ("solution remapping").

In a street canyon (long straight walls, flat ground) nothing in the scan fixes the travel along the street:
GICP's Hessian has a near-zero eigenvalue in that direction and its answer there is noise, or worse, the pull
of sensor-fixed patterns (the ground's rings move with the LiDAR) towards zero motion. Along such directions
the prediction is kept; along the well-constrained ones the registration wins (Zhang, Kaess & Singh, "On
degeneracy of optimization-based state estimation problems", ICRA 2016).

The Hessian is the one small_gicp returns: for a right perturbation ``T @ exp([w, v])`` (rotation first) in
the source frame. The correction prediction -> registration is expressed in the same tangent space (as a
rotation vector and a translation: at the size of one frame's correction the difference to the SE(3) log is
second order), projected onto the eigenvectors whose eigenvalue per inlier reaches ``min_eigenvalue``, and
applied to the prediction.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class Remapped:
    T: np.ndarray  # 4x4 float64 fused pose
    degenerate_directions: int  # eigen-directions that took the prediction
    min_eigenvalue: float  # smallest Hessian eigenvalue per inlier (how weak the weakest direction is)


def hessian_eigen(hessian: np.ndarray, inliers: int) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues per inlier (ascending) and eigenvectors (columns) of a 6x6 registration Hessian."""
    values, vectors = np.linalg.eigh(0.5 * (hessian + hessian.T) / max(inliers, 1))
    return values, vectors


def remap_degenerate(T_prediction: np.ndarray, T_registered: np.ndarray, hessian: np.ndarray, inliers: int,
                     min_eigenvalue: float) -> Remapped:
    """``T_*``: the same transform (e.g. T_odom_lidar) as predicted and as registered; ``hessian`` at the
    registered solution. ``min_eigenvalue`` 0 disables the remapping."""
    values, vectors = hessian_eigen(hessian, inliers)
    weak = values < min_eigenvalue
    if not weak.any():
        return Remapped(np.array(T_registered, dtype=np.float64), 0, float(values[0]))
    correction = np.linalg.inv(T_prediction) @ T_registered
    xi = np.concatenate([Rotation.from_matrix(correction[:3, :3]).as_rotvec(), correction[:3, 3]])
    strong = vectors[:, ~weak]
    xi = strong @ (strong.T @ xi)  # drop the components along weak directions
    kept = np.eye(4)
    kept[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    kept[:3, 3] = xi[3:]
    return Remapped(T_prediction @ kept, int(weak.sum()), float(values[0]))
