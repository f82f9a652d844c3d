"""Small SE(3) helpers on 4x4 float64 arrays (no dependencies beyond numpy)."""
from __future__ import annotations

import numpy as np


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (cheaper and better conditioned than np.linalg.inv)."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def rotation_angle(T: np.ndarray) -> float:
    """Angle (rad) of the rotation block."""
    return float(np.arccos(np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))


def translation_norm(T: np.ndarray) -> float:
    return float(np.linalg.norm(T[:3, 3]))


def transform_points(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return np.asarray(xyz, dtype=np.float64)[:, :3] @ T[:3, :3].T + T[:3, 3]


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation about z."""
    return (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2)))


def orthonormalized(T: np.ndarray) -> np.ndarray:
    """T with its rotation block projected onto SO(3). Chained products (pose @ delta @ ...) drift
    off SO(3) by rounding, and the drift grows geometrically when fed back as an initial guess."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = R
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out
