"""Scan preprocessing: range crop, voxel grid (mean per voxel, with the point->voxel map kept so
perception can label the downsampled scan), statistical outlier removal on the voxels.

The k-d tree built for outlier removal is returned so odometry reuses it for covariances: odometry
registers all voxels (an isolated outlier finds no correspondence, so it is harmless there), the
keyframe scan keeps only the inliers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import small_gicp

from agent.config import PreprocessConfig


@dataclass(frozen=True)
class PreprocessedScan:
    cropped: np.ndarray  # (M,4) float32 finite points inside the range band, full resolution
    cropped_index: np.ndarray  # (M,) indices of ``cropped`` in the raw scan
    voxel_of_cropped: np.ndarray  # (M,) index into ``points`` of each cropped point's voxel; -1 = removed outlier
    points: np.ndarray  # (P,4) float32 inlier voxel means x, y, z, intensity (the keyframe scan)
    voxels: np.ndarray  # (V,4) float32 all voxel means, outliers included (odometry input)
    tree: small_gicp.KdTree | None  # k-d tree over ``voxels`` (None when outlier removal is off)
    n_raw: int
    n_outliers: int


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
    starts = np.flatnonzero(first)
    voxel_of_point = np.empty(len(key), np.int64)
    voxel_of_point[order] = np.cumsum(first) - 1
    sums = np.add.reduceat(points[order], starts, axis=0, dtype=np.float64)
    counts = np.diff(np.append(starts, len(key)))
    return (sums / counts[:, None]).astype(np.float32), voxel_of_point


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
        return PreprocessedScan(empty, index, np.zeros(0, np.int64), empty, empty, None, len(points), 0)
    voxels, voxel_of = voxel_means(cropped, config.voxel_size_m)
    kept, tree, n_out = voxels, None, 0
    if config.outlier_neighbors > 0 and len(voxels) > config.outlier_neighbors + 1:
        keep, tree = statistical_inliers(voxels[:, :3], config.outlier_neighbors, config.outlier_std_ratio,
                                         config.num_threads)
        n_out = int((~keep).sum())
        if n_out:
            new_index = np.full(len(voxels), -1, np.int64)
            new_index[keep] = np.arange(len(voxels) - n_out)
            voxel_of, kept = new_index[voxel_of], voxels[keep]
    return PreprocessedScan(cropped, index, voxel_of, kept, voxels, tree, len(points), n_out)
