"""Scan preprocessing: range crop, voxel grid (mean per voxel, with the point->voxel map kept so
perception can label the downsampled scan), statistical outlier removal on the voxels.

Only keyframe scans are kept, so outlier removal runs when the keyframe scan (``points``,
``voxel_of_cropped``) is first asked for (``lazy_outliers``, the default): odometry registers all
voxels (an isolated outlier finds no correspondence, so it is harmless there) and perception uses the
full-resolution cropped points, so a non-keyframe never pays for the k-NN search. With
``lazy_outliers = False`` (the previous pipeline) it runs on every scan and its k-d tree is offered
to odometry for covariances.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import small_gicp

from urbansg.core.agent_config import PreprocessConfig


@dataclass(frozen=True, eq=False)
class PreprocessedScan:
    cropped: np.ndarray  # (M,4) float32 finite points inside the range band, full resolution
    cropped_index: np.ndarray  # (M,) indices of ``cropped`` in the raw scan
    voxels: np.ndarray  # (V,4) float32 all voxel means, outliers included (odometry input)
    voxel_of_all: np.ndarray  # (M,) index into ``voxels`` of each cropped point's voxel
    n_raw: int
    config: PreprocessConfig = field(default_factory=PreprocessConfig, repr=False)

    @cached_property
    def _outliers(self) -> tuple[np.ndarray | None, small_gicp.KdTree | None]:
        """(inlier mask over ``voxels`` or None when nothing was tested, k-d tree over ``voxels``)."""
        c = self.config
        if c.outlier_neighbors <= 0 or len(self.voxels) <= c.outlier_neighbors + 1:
            return None, None
        return statistical_inliers(self.voxels[:, :3], c.outlier_neighbors, c.outlier_std_ratio, c.num_threads)

    @property
    def tree(self) -> small_gicp.KdTree | None:
        """k-d tree over ``voxels`` built by outlier removal (None when it is off)."""
        return self._outliers[1]

    @cached_property
    def n_outliers(self) -> int:
        keep = self._outliers[0]
        return 0 if keep is None else int((~keep).sum())

    @cached_property
    def points(self) -> np.ndarray:
        """(P,4) float32 inlier voxel means x, y, z, intensity (the keyframe scan)."""
        keep = self._outliers[0]
        return self.voxels if keep is None or keep.all() else self.voxels[keep]

    @cached_property
    def voxel_of_cropped(self) -> np.ndarray:
        """(M,) index into ``points`` of each cropped point's voxel; -1 = removed outlier."""
        keep = self._outliers[0]
        if keep is None or keep.all():
            return self.voxel_of_all
        new_index = np.full(len(self.voxels), -1, np.int64)
        new_index[keep] = np.arange(int(keep.sum()))
        return new_index[self.voxel_of_all]


def crop_range(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """Indices of finite points with min_range <= |xyz| <= max_range."""
    xyz = points[:, :3]
    with np.errstate(invalid="ignore", over="ignore"):
        r2 = np.einsum("ij,ij->i", xyz, xyz)  # NaN/inf make r2 NaN/inf, which both comparisons reject
        keep = (r2 >= min_range * min_range) & (r2 <= max_range * max_range)
    if points.shape[1] >= 4:
        keep &= np.isfinite(points[:, 3])
    return np.flatnonzero(keep)


def voxel_means(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """(means (V,C) float32, voxel index (N,)) for a voxel grid anchored at the origin."""
    cells = np.floor(np.ascontiguousarray(points[:, :3].T) * np.float32(1.0 / voxel)).astype(np.int64)  # (3,N) rows
    key = np.zeros(points.shape[0], np.int64)
    for axis, shift in enumerate((42, 21, 0)):
        row = cells[axis]
        low = row.min()
        if row.max() - low >= 1 << 21:
            raise ValueError("scan extent too large for the voxel key (2^21 cells per axis)")
        key |= (row - low) << shift
    order = np.argsort(key)
    sorted_key = key[order]
    first = np.empty(len(key), bool)
    first[:1] = True
    np.not_equal(sorted_key[1:], sorted_key[:-1], out=first[1:])
    voxel_of_point = np.empty(len(key), np.int64)
    voxel_of_point[order] = np.cumsum(first) - 1
    n = int(np.count_nonzero(first))
    # per-channel bincounts: O(N), several times faster than reduceat over the gathered (N,C) rows
    counts = np.bincount(voxel_of_point, minlength=n).astype(np.float64)
    means = np.empty((n, points.shape[1]), np.float32)
    for c in range(points.shape[1]):
        means[:, c] = np.bincount(voxel_of_point, weights=points[:, c], minlength=n) / counts
    return means, voxel_of_point


def statistical_inliers(xyz: np.ndarray, k: int, std_ratio: float, num_threads: int):
    """(inlier mask, k-d tree over xyz): a point is an outlier when its mean distance to its k
    nearest neighbours exceeds the mean of that statistic by ``std_ratio`` standard deviations."""
    xyz64 = np.ascontiguousarray(xyz, dtype=np.float64)
    tree = small_gicp.KdTree(xyz64, num_threads=num_threads)
    _, sq = tree.batch_knn_search(xyz64, k + 1, num_threads=num_threads)  # the first neighbour is the point itself
    mean_dist = np.sqrt(np.maximum(np.asarray(sq)[:, 1:], 0.0)).mean(axis=1)
    return mean_dist <= mean_dist.mean() + std_ratio * mean_dist.std(), tree


def preprocess(points: np.ndarray, config: PreprocessConfig = PreprocessConfig()) -> PreprocessedScan:
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] < 4:
        raise ValueError(f"a scan is (N,4) x, y, z, intensity; got shape {points.shape}")
    index = crop_range(points, config.min_range_m, config.max_range_m)
    cropped = points[index, :4]
    if len(cropped) == 0:
        empty = np.zeros((0, 4), np.float32)
        return PreprocessedScan(empty, index, empty, np.zeros(0, np.int64), len(points), config)
    voxels, voxel_of = voxel_means(cropped, config.voxel_size_m)
    scan = PreprocessedScan(cropped, index, voxels, voxel_of, len(points), config)
    if not config.lazy_outliers:
        scan.points  # noqa: B018 -- the previous pipeline: outlier removal (and its k-d tree) on every scan
    return scan
