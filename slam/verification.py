"""Loop verification by small_gicp GICP (lidar/registration.py), and removal of dynamic points.

Two stages: a coarse alignment with a wide correspondence gate (the Scan Context yaw only gives the
rotation), then a fine one whose inlier ratio says how much of the scans really overlap.
Acceptance needs all of: converged, fitness (mean squared residual within the gate) small enough,
enough inliers, a plausible offset for "the same place", and a well-constrained fine alignment: in a street
canyon GICP cannot tell where along the street the two scans are, matches with a good fitness at any offset
along it, and such a loop (seen on Oxford: 3.9 and 6.4 m off, 0.1 degrees) would pull the maps apart.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from urbansg.lidar.degeneracy import hessian_eigen
from urbansg.lidar.registration import PreparedScan, RegistrationConfig, fitness_score, prepare_scan, register
from urbansg.core.slam_config import SlamConfig

# SemanticKITTI classes treated as dynamic: car, person, bicyclist, and every moving-* class.
DYNAMIC_CLASSES = (10, 30, 31)
MOVING_CLASS_MIN = 252


@dataclass(frozen=True)
class LoopVerdict:
    accepted: bool
    T_target_source: np.ndarray  # 4x4 float64, fine-stage result
    fitness: float
    inlier_ratio: float
    converged: bool
    reason: str  # "ok" or which criterion failed


def static_points(points: np.ndarray, labels: np.ndarray | None) -> np.ndarray:
    """Points without the dynamic classes (all points when the agent sent no labels)."""
    if labels is None or len(labels) != len(points):
        return points
    semantic = np.asarray(labels, dtype=np.uint32) & 0xFFFF
    dynamic = np.isin(semantic, DYNAMIC_CLASSES) | (semantic >= MOVING_CLASS_MIN)
    return points[~dynamic]


def prepare_for_matching(points: np.ndarray, labels: np.ndarray | None, config: SlamConfig) -> PreparedScan:
    kept = static_points(points, labels) if config.drop_dynamic else points
    return prepare_scan(kept, RegistrationConfig(voxel_size=config.scan_voxel, num_threads=config.prepare_threads))


def coarse_fitness_hopeless(coarse_fitness: float, config: SlamConfig) -> bool:
    """Whether the coarse stage's fitness is so far above the limit that the fine stage cannot bring it under.

    Not a proof: the fine stage (1 m correspondences, from the coarse result) changed the fitness by a factor
    0.66-1.20 in 883 two-stage verifications of showcase replays (docs/SLAM.md), and no accepted loop had a coarse
    fitness above 0.99 times the limit; ``verify_coarse_fitness_factor`` = 1.5 leaves a margin."""
    factor = config.verify_coarse_fitness_factor
    return factor > 0 and not coarse_fitness <= factor * config.verify_max_fitness


def verify_loop(target: PreparedScan, source: PreparedScan, T_target_source_init: np.ndarray,
                config: SlamConfig = SlamConfig()) -> LoopVerdict:
    # Each stage stops after its own number of iterations: GICP stops as soon as it converges, so a match that
    # converges within the limit gets bit-for-bit the result it would get with more.
    base = RegistrationConfig(voxel_size=config.scan_voxel, num_threads=config.verify_threads)
    # The coarse stage only has to bring the scans within the fine stage's reach: a sparser source does (its
    # fitness is still that of the full scan, the criterion the coarse-fitness bound was measured with).
    coarse_source = source.coarser(config.verify_coarse_voxel) if config.verify_coarse_voxel > config.scan_voxel else source
    coarse = register(target, coarse_source, T_target_source_init,
                      replace(base, max_correspondence_distance=config.verify_coarse_corr,
                              max_iterations=min(config.verify_max_iterations, config.verify_coarse_max_iterations)),
                      None)  # its fitness only when it converged
    if not coarse.converged:  # refused whatever the fine stage would give: skip it
        return LoopVerdict(False, coarse.T_target_source, float("nan"), coarse.inlier_ratio, False, "not converged")
    coarse_fitness = fitness_score(target, source, coarse.T_target_source, config.verify_fitness_gate)
    if coarse_fitness_hopeless(coarse_fitness, config):
        return LoopVerdict(False, coarse.T_target_source, coarse_fitness, coarse.inlier_ratio, True,
                           f"coarse fitness {coarse_fitness:.3f} > {config.verify_coarse_fitness_factor:g} x "
                           f"{config.verify_max_fitness}")
    fine = register(target, source, coarse.T_target_source,
                    replace(base, max_correspondence_distance=config.verify_fine_corr,
                            max_iterations=min(config.verify_max_iterations, config.verify_fine_max_iterations)),
                    config.verify_fitness_gate)
    T = fine.T_target_source
    offset = float(np.linalg.norm(T[:3, 3]))
    if not fine.converged:
        reason = "not converged"
    elif not fine.fitness <= config.verify_max_fitness:
        reason = f"fitness {fine.fitness:.3f} > {config.verify_max_fitness}"
    elif fine.inlier_ratio < config.verify_min_inlier_ratio:
        reason = f"inlier ratio {fine.inlier_ratio:.2f} < {config.verify_min_inlier_ratio}"
    elif offset > config.verify_max_translation:
        reason = f"offset {offset:.1f} m > {config.verify_max_translation} m"
    elif (weakest := hessian_eigen(fine.hessian, fine.num_inliers)[0][0]) < config.verify_min_eigenvalue:
        reason = f"degenerate: weakest direction {weakest:.1f} < {config.verify_min_eigenvalue} per inlier"
    else:
        reason = "ok"
    return LoopVerdict(reason == "ok", T, fine.fitness, fine.inlier_ratio, fine.converged, reason)
