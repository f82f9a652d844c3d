"""The project's one rigid-transform module (ground floor: numpy, scipy and the standard library only).

Poses are 4x4 float64 arrays; angles are radians; quaternions are (w, x, y, z) (scalar first) unless a name says
otherwise; yaw is the angle about z, counter-clockwise seen from above (x towards y).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


# -- rigid transforms -----------------------------------------------------------------------------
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


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (cheaper and better conditioned than np.linalg.inv)."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def rotation_angle(T: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of the rotation block of T (a 4x4 pose or a 3x3 rotation)."""
    R = np.asarray(T)[:3, :3]
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def translation_norm(T: np.ndarray) -> float:
    """Length (m) of the translation of T."""
    return float(np.linalg.norm(T[:3, 3]))


def pose_error(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) of ``inverse(A) @ B``: how far pose B is from pose A (e.g. A the reference)."""
    E = inverse(A) @ B
    return translation_norm(E), rotation_angle(E)


def transform_points(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Points (N, >=3; the first three columns are used) moved by T: (N, 3) float64."""
    return np.asarray(xyz, dtype=np.float64)[:, :3] @ T[:3, :3].T + T[:3, 3]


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


# -- yaw (rotation about z) -----------------------------------------------------------------------
def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the rotation by ``yaw`` about z."""
    return (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2)))


def yaw_from_quaternion(quat_wxyz) -> float:
    """Yaw (rad, in [-pi, pi]) of a quaternion (w, x, y, z), any non-zero length: the heading in the x-y plane of
    the rotated x axis (atan2 of R[1, 0], R[0, 0]); for a pure rotation about z, exactly that rotation's angle."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def pose_from_xy_yaw(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    """4x4 pose rotated by ``yaw`` about z and translated to (x, y, z)."""
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T


# -- alignment of point sets ----------------------------------------------------------------------
def umeyama_rigid(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """4x4 T minimising sum |dst - T src|^2 over all rotations (3 DoF) and translations (Umeyama/Kabsch, no scale).

    ``src``, ``dst``: (N, 3) corresponding points, N >= 3 not collinear for a unique rotation."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    cov = (dst - mu_d).T @ (src - mu_s) / len(src)
    U, _, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    T = np.eye(4)
    T[:3, :3] = U @ S @ Vt
    T[:3, 3] = mu_d - T[:3, :3] @ mu_s
    return T


def umeyama_ground_plane(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """4x4 T minimising sum |dst - T src|^2 over rotations about z only (yaw) and x-y-z translations: 4 DoF.

    Not a special case of ``umeyama_rigid`` (which may tilt the result): for gravity-aligned frames (a level LiDAR
    on flat ground; the SLAM world is the first keyframe's), where a full 3-D alignment of a nearly straight drive
    is ill-posed (any roll about the route fits). Needs N >= 2 points not all on one vertical line."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    H = (src[:, :2] - mu_s[:2]).T @ (dst[:, :2] - mu_d[:2])
    T = pose_from_xy_yaw(0.0, 0.0, float(np.arctan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])))
    T[:3, 3] = mu_d - T[:3, :3] @ mu_s
    return T
