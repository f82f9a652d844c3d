"""A plain folder of LiDAR scans: ``folder:PATH``.

Scans are the folder's ``*.bin`` (KITTI layout: float32 x, y, z, intensity), ``*.pcd`` and ``*.ply`` files (read
with Open3D's tensor I/O: positions, and ``intensity`` when the file has it), in file-name order. Stamps come from
``timestamps.txt`` or ``times.txt`` beside them (one number per scan, seconds), else 10 Hz from 0. No cameras, no
ground truth. A file that cannot be read, or a stamps file of another length, is a one-line DatasetError naming it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from urbansg.sources.base import DatasetError, Frame

SCAN_SUFFIXES = (".bin", ".pcd", ".ply")
STAMP_FILES = ("timestamps.txt", "times.txt")


class ScanFolder:
    def __init__(self, path: str | Path, agent_id: str | None = None):
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetError(f"folder:{path}: no such folder")
        self.scans = sorted(p for p in self.path.iterdir() if p.suffix.lower() in SCAN_SUFFIXES)
        if not self.scans:
            raise DatasetError(f"folder:{path}: no scans (*.bin, *.pcd or *.ply)")
        self.name = f"folder:{self.path.name}"
        self.agent_id = agent_id or f"folder_{self.path.name}"
        self.stamps = self._stamps()

    def _stamps(self) -> np.ndarray:
        for name in STAMP_FILES:
            file = self.path / name
            if file.exists():
                try:
                    stamps = np.loadtxt(file, ndmin=1, dtype=np.float64)
                except ValueError as exc:
                    raise DatasetError(f"{file}: not one number per line ({exc})") from None
                if len(stamps) != len(self.scans):
                    raise DatasetError(f"{file}: {len(stamps)} stamps for {len(self.scans)} scans")
                if np.any(np.diff(stamps) <= 0):
                    raise DatasetError(f"{file}: stamps must increase")
                return stamps
        return np.arange(len(self.scans)) * 0.1

    def __len__(self) -> int:
        return len(self.scans)

    def points(self, i: int) -> np.ndarray:
        """(N, 4) float32 x, y, z, intensity of scan ``i``."""
        scan = self.scans[i]
        if scan.suffix.lower() == ".bin":
            raw = np.fromfile(scan, dtype=np.float32)
            if raw.size % 4:
                raise DatasetError(f"{scan}: {raw.size} floats is not a whole number of x, y, z, intensity points")
            return raw.reshape(-1, 4)
        import open3d as o3d

        cloud = o3d.t.io.read_point_cloud(str(scan))
        if "positions" not in cloud.point or len(cloud.point.positions) == 0:
            raise DatasetError(f"{scan}: no points could be read (is it a point cloud?)")
        xyz = cloud.point.positions.numpy().astype(np.float32).reshape(-1, 3)
        intensity = cloud.point.intensity.numpy().astype(np.float32).reshape(-1, 1) if "intensity" in cloud.point \
            else np.zeros((len(xyz), 1), np.float32)
        return np.hstack([xyz, intensity])

    def frame(self, i: int) -> Frame:
        return Frame(self.agent_id, i, float(self.stamps[i]), self.points(i), None, (), None, None)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)
