"""Rigid-transform helpers shared by every component (poses are 4x4 float64 arrays)."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def matrix_from_tq(translation, quat_wxyz) -> np.ndarray:
    """4x4 T from translation (3,) and unit quaternion (w, x, y, z)."""
    w, x, y, z = quat_wxyz
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = translation
    return T


def tq_from_matrix(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation (3,), quaternion (w, x, y, z) with w >= 0) of a 4x4 rigid transform."""
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    q = np.array([w, x, y, z])
    if q[0] < 0:
        q = -q
    return np.asarray(T[:3, 3], dtype=np.float64).copy(), q


def rotation_error(R: np.ndarray) -> float:
    """How far R is from a proper rotation: max of |R^T R - I| and |det R - 1|."""
    return float(max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0)))
