"""Scan registration with small_gicp (measured best here: see ../shared/REFERENCE.md).

Prepare each scan once (voxel downsampling, covariances, k-d tree) and reuse it for every
alignment it takes part in; preparing costs about as much as one alignment.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import small_gicp


@dataclass(frozen=True)
class RegistrationConfig:
    voxel_size: float = 0.25  # downsampling before covariance estimation
    num_neighbors: int = 10  # for covariance estimation
    max_correspondence_distance: float = 1.0
    max_iterations: int = 30
    num_threads: int = 2
    registration_type: str = "GICP"  # or "VGICP", "PLANE_ICP", "ICP"
    vgicp_voxel_size: float = 1.0  # Gaussian voxel size of the target for VGICP


@dataclass(frozen=True)
class PreparedScan:
    """A downsampled scan with covariances and a k-d tree, ready to be a source or a target."""

    cloud: small_gicp.PointCloud
    tree: small_gicp.KdTree
    _voxel_maps: dict = field(default_factory=dict, compare=False, repr=False)  # leaf size -> GaussianVoxelMap, coarser copies

    def voxel_map(self, leaf_size: float) -> small_gicp.GaussianVoxelMap:
        """The scan as a Gaussian voxel map (VGICP target), built once per leaf size."""
        if leaf_size not in self._voxel_maps:
            voxels = small_gicp.GaussianVoxelMap(leaf_size)
            voxels.insert(self.cloud)
            self._voxel_maps[leaf_size] = voxels
        return self._voxel_maps[leaf_size]

    def coarser(self, voxel_size: float, num_neighbors: int = 10) -> "PreparedScan":
        """The scan downsampled again to ``voxel_size`` (covariances and k-d tree of its own), built once per size:
        a cheaper source for a first, wide alignment."""
        key = ("coarser", voxel_size, num_neighbors)
        if key not in self._voxel_maps:
            cloud, tree = small_gicp.preprocess_points(self.points, downsampling_resolution=voxel_size,
                                                       num_neighbors=num_neighbors, num_threads=1)
            self._voxel_maps[key] = PreparedScan(cloud, tree)
        return self._voxel_maps[key]

    @property
    def points(self) -> np.ndarray:
        """(N, 3) float64 downsampled points."""
        return np.asarray(self.cloud.points())[:, :3]

    def __len__(self) -> int:
        return self.cloud.size()


@dataclass(frozen=True)
class RegistrationResult:
    T_target_source: np.ndarray  # 4x4 float64
    converged: bool
    iterations: int
    num_inliers: int
    inlier_ratio: float  # num_inliers / source points
    error: float  # the optimiser's final cost (sum over inliers)
    fitness: float  # mean squared distance of source points to their nearest target point within the gate
    hessian: np.ndarray = field(compare=False, repr=False)
    # 6x6 Gauss-Newton Hessian at the solution, for a right perturbation T_target_source @ exp([w, v]) in the
    # source frame (rotation first, as small_gicp orders it): its weak eigen-directions are what the scene
    # does not constrain (e.g. travel along a corridor)


def prepare_scan(points: np.ndarray, config: RegistrationConfig = RegistrationConfig()) -> PreparedScan:
    """``points``: (N, >=3) in the scan's own frame; only x, y, z are used."""
    xyz = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    if len(xyz) < config.num_neighbors + 1:
        raise ValueError(f"a scan needs more than {config.num_neighbors} points to register, got {len(xyz)}")
    cloud, tree = small_gicp.preprocess_points(xyz, downsampling_resolution=config.voxel_size,
                                               num_neighbors=config.num_neighbors, num_threads=config.num_threads)
    return PreparedScan(cloud, tree)


def prepare_downsampled(points: np.ndarray, config: RegistrationConfig = RegistrationConfig(),
                        tree: small_gicp.KdTree | None = None) -> PreparedScan:
    """Like ``prepare_scan`` for points that are already voxel-downsampled (no second voxel grid).

    ``tree``: a k-d tree already built over exactly these points (e.g. for outlier removal), reused.
    """
    xyz = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    if len(xyz) < config.num_neighbors + 1:
        raise ValueError(f"a scan needs more than {config.num_neighbors} points to register, got {len(xyz)}")
    cloud = small_gicp.PointCloud(xyz)
    tree = tree if tree is not None else small_gicp.KdTree(cloud, num_threads=config.num_threads)
    small_gicp.estimate_covariances(cloud, tree, num_neighbors=config.num_neighbors, num_threads=config.num_threads)
    return PreparedScan(cloud, tree)


def register(target: PreparedScan, source: PreparedScan, T_target_source_init: np.ndarray | None = None,
             config: RegistrationConfig = RegistrationConfig(), fitness_gate: float | None = 5.0) -> RegistrationResult:
    """Align ``source`` onto ``target``; the result maps source-frame points into the target frame.

    ``fitness`` follows the loop-verification criterion of the method: the mean squared residual of
    source points whose nearest target point lies within ``fitness_gate`` metres (inf if none does).
    ``fitness_gate=None`` skips that extra nearest-neighbour pass (fitness is then NaN), e.g. for odometry.
    """
    init = np.eye(4) if T_target_source_init is None else np.asarray(T_target_source_init, dtype=np.float64)
    if config.registration_type == "VGICP":  # small_gicp runs VGICP only against a Gaussian voxel map
        result = small_gicp.align(target.voxel_map(config.vgicp_voxel_size), source.cloud, init_T_target_source=init,
                                  max_correspondence_distance=config.max_correspondence_distance,
                                  num_threads=config.num_threads, max_iterations=config.max_iterations)
    else:
        result = small_gicp.align(target.cloud, source.cloud, target.tree, init_T_target_source=init,
                                  registration_type=config.registration_type,
                                  max_correspondence_distance=config.max_correspondence_distance,
                                  num_threads=config.num_threads, max_iterations=config.max_iterations)
    T = np.asarray(result.T_target_source, dtype=np.float64)
    return RegistrationResult(T, bool(result.converged), int(result.iterations), int(result.num_inliers),
                              result.num_inliers / max(len(source), 1), float(result.error),
                              fitness_score(target, source, T, fitness_gate) if fitness_gate is not None else float("nan"),
                              np.array(result.H, dtype=np.float64))


def register_to_voxel_map(voxel_map: small_gicp.GaussianVoxelMap, source: PreparedScan,
                          T_map_source_init: np.ndarray | None = None,
                          config: RegistrationConfig = RegistrationConfig()) -> RegistrationResult:
    """VGICP of ``source`` against a Gaussian voxel map (e.g. a local map of several scans); the result
    maps source points into the map frame. ``fitness`` is NaN (a voxel map has no points to measure)."""
    init = np.eye(4) if T_map_source_init is None else np.asarray(T_map_source_init, dtype=np.float64)
    result = small_gicp.align(voxel_map, source.cloud, init_T_target_source=init,
                              max_correspondence_distance=config.max_correspondence_distance,
                              num_threads=config.num_threads, max_iterations=config.max_iterations)
    return RegistrationResult(np.array(result.T_target_source, dtype=np.float64), bool(result.converged),
                              int(result.iterations), int(result.num_inliers), result.num_inliers / max(len(source), 1),
                              float(result.error), float("nan"), np.array(result.H, dtype=np.float64))


def fitness_score(target: PreparedScan, source: PreparedScan, T_target_source: np.ndarray, gate: float = 5.0) -> float:
    moved = source.points @ T_target_source[:3, :3].T + T_target_source[:3, 3]
    indices, sq_dists = target.tree.batch_nearest_neighbor_search(moved, num_threads=1)
    sq = np.asarray(sq_dists, dtype=np.float64)
    inliers = sq[sq <= gate * gate]
    return float(inliers.mean()) if len(inliers) else float("inf")
