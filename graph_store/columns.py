"""Column layouts shared by the store's tables: poses as translation + quaternion, boxes as 10 numbers."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from urbansg.core.geometry import matrix_from_tq, tq_from_matrix

POSE_FIELDS = ("tx", "ty", "tz", "qw", "qx", "qy", "qz")
BOX_FIELDS = ("box_cx", "box_cy", "box_cz", "box_sx", "box_sy", "box_sz", "box_qw", "box_qx", "box_qy", "box_qz")


def pose_columns(prefix: str, poses: Sequence[np.ndarray]) -> dict[str, list[float]]:
    """Column-wise translation + quaternion of 4x4 poses, named ``<prefix>_tx`` ..."""
    tq = [tq_from_matrix(T) for T in poses]
    values = [list(t) + list(q) for t, q in tq]
    return {f"{prefix}_{name}": [float(v[i]) for v in values] for i, name in enumerate(POSE_FIELDS)}


def pose_from_row(row, prefix: str) -> np.ndarray:
    m = row._mapping
    t = [m[f"{prefix}_{n}"] for n in POSE_FIELDS[:3]]
    q = [m[f"{prefix}_{n}"] for n in POSE_FIELDS[3:]]
    return matrix_from_tq(t, q)


def box_columns(boxes: Sequence) -> dict[str, list]:
    """Column-wise box fields; None boxes become NULLs."""
    rows = [None if b is None else [*b.center, *b.size, *b.quat_wxyz] for b in boxes]
    return {name: [None if r is None else float(r[i]) for r in rows] for i, name in enumerate(BOX_FIELDS)}
