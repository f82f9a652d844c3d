"""TUM trajectory files: one pose per line, ``t x y z qx qy qz qw`` (Hamilton, scalar last)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from urbansg.sources.base import DatasetError


@dataclass(frozen=True)
class Trajectory:
    stamps: np.ndarray  # (N,) seconds
    poses: np.ndarray  # (N,4,4) float64 T_world_body

    def __len__(self) -> int:
        return len(self.stamps)


def read_tum(path: str | Path) -> Trajectory:
    rows = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        values = line.replace(",", " ").split()
        if len(values) != 8:
            raise DatasetError(f"{path}:{lineno}: expected 8 values (t x y z qx qy qz qw), got {len(values)}")
        rows.append([float(v) for v in values])
    if not rows:
        raise DatasetError(f"{path}: no poses")
    data = np.asarray(rows)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(data[:, 4:8]).as_matrix()
    poses[:, :3, 3] = data[:, 1:4]
    return Trajectory(stamps=data[:, 0], poses=poses)


def write_tum(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """TUM lines at full precision: every number reads back to the same double."""
    quats = Rotation.from_matrix(np.asarray(poses)[:, :3, :3]).as_quat()
    with open(path, "w") as fh:
        fh.write("# t x y z qx qy qz qw\n")
        for t, T, q in zip(stamps, poses, quats):
            fh.write(" ".join(repr(float(v)) for v in (t, *T[:3, 3], *q)) + "\n")


def write_kitti(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> Path:
    """KITTI odometry lines (the 3x4 [R|t] row-major, as kiss-icp and evo read them) at full precision, and the
    stamps beside them in ``<stem>.times.txt`` (KITTI keeps times in a file of their own); returns that path."""
    path = Path(path)
    with open(path, "w") as fh:
        for T in np.asarray(poses):
            fh.write(" ".join(repr(float(v)) for v in T[:3, :4].reshape(-1)) + "\n")
    times = path.with_name(path.stem + ".times.txt")
    times.write_text("".join(f"{float(t)!r}\n" for t in stamps))
    return times


TRAJECTORY_FORMATS = ("tum", "kitti")


def write_trajectory(path: str | Path, stamps: np.ndarray, poses: np.ndarray, fmt: str = "tum") -> None:
    if fmt == "kitti":
        write_kitti(path, stamps, poses)
    elif fmt == "tum":
        write_tum(path, stamps, poses)
    else:
        raise ValueError(f"trajectory format {fmt!r}: one of {', '.join(TRAJECTORY_FORMATS)}")
