"""The ``slam`` section of the one configuration (urbansg.core.config): ``[slam]`` in the file,
``URBANSG_SLAM__SC_THRESHOLD=0.3`` in the environment. Defaults from ../shared/REFERENCE.md, tuned in docs/SLAM.md.
"""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class SlamConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    # -- Scan Context (Kim & Kim 2018) -------------------------------------------------------
    sc_rings: int = Field(20, description="radial bins of the descriptor")
    sc_sectors: int = Field(60, description="azimuthal bins of the descriptor")
    sc_max_radius: float = Field(80.0, description="points beyond this range (m) are ignored")
    sc_height_offset: float = Field(2.0, description="added to z so ground returns are positive (sensor ~1.8 m up)")
    sc_candidates: int = Field(10, description="ring-key nearest neighbours compared by column-shift distance")
    sc_exclude_recent: int = Field(10, description="the querying agent's own most recent keyframes never match")
    sc_threshold: float = Field(0.35, description="column-shift distance below which a candidate is verified")
    sc_min_travel_same_agent: float = Field(100.0, description="own-trajectory candidates must be this far back (m)")
    sc_same_map_max_dist: float = Field(50.0, description="a candidate in the query's own map must be this close (m)")
    same_map_max_rotation: float = Field(30.0, description="a Scan Context loop within one map whose rotation differs from the map's estimate by more than this (deg) is rejected")
    ring_key_search: str = Field("faiss", description="'faiss' (IndexFlatL2) or 'brute' (numpy, for tests)")

    # -- proximity candidates within a joined map -----------------------------------------------
    prox_radius: float = Field(25.0, description="candidates within this distance of the current estimate (m)")
    prox_min_travel: float = Field(100.0, description="own keyframes must be this much travel apart (m)")
    loop_min_spacing: float = Field(20.0, description="travel (m) between accepted loop edges of one agent")

    # -- verification (small_gicp GICP) -------------------------------------------------------
    scan_voxel: float = Field(0.5, description="voxel size (m) of scans prepared for verification")
    verify_coarse_corr: float = Field(10.0, description="max correspondence (m) of the first GICP stage")
    verify_coarse_voxel: float = Field(1.0, description="the coarse stage aligns the source scan downsampled to this voxel (m) (0: the scan_voxel scan); the fine stage uses the full scan")
    verify_fine_corr: float = Field(1.0, description="max correspondence (m) of the refining GICP stage")
    verify_max_fitness: float = Field(0.7, description="accept when the mean squared residual within 5 m <= this")
    verify_fitness_gate: float = Field(5.0, description="residual gate (m) of the fitness score")
    verify_min_inlier_ratio: float = Field(0.5, description="fraction of source points within fine correspondence")
    verify_max_translation: float = Field(12.0, description="a place match further apart than this (m) is rejected")
    verify_min_eigenvalue: float = Field(10.0, description="reject a match whose GICP Hessian has a direction weaker than this per inlier (0: off)")
    verify_half_turn: bool = Field(True, description="when a Scan Context match fails from its yaw, verify it again turned by 180 deg")
    join_confirmations: int = Field(2, description="a loop that would join two maps is applied only when this many more keyframe pairs across the two maps match at the transform it implies (0: off)")
    verify_max_fitness_join: float = Field(1.2, description="fitness limit of matches between two maps when joins are confirmed (join_confirmations > 0)")
    join_confirm_spacing: float = Field(6.0, description="travel (m) between the keyframes that confirm a map join")
    join_confirm_t: float = Field(1.0, description="a confirming match must land within this (m) of the joining loop's prediction")
    join_confirm_r: float = Field(2.0, description="... and within this (deg)")
    join_pending_m: float = Field(30.0, description="a verified, unconfirmed join is retried as either agent's keyframes arrive, up to this much travel (m) past its pair")
    join_confirm_neighbours: int = Field(2, ge=1, description="a confirming keyframe is tried against this many keyframes of the other map nearest its predicted pose")
    join_confirm_max_dist: float = Field(10.0, description="a confirming keyframe's predicted position must be this close (m) to a keyframe of the other map")
    verify_threads: int = Field(1, description="small_gicp alignment threads (1 keeps results bit-for-bit reproducible)")
    verify_max_iterations: int = Field(20, description="GICP iterations per stage at most (wrong places rarely converge)")
    verify_coarse_max_iterations: int = Field(10, ge=1, description="GICP iterations of the coarse stage (at most verify_max_iterations): a candidate not converged by then is refused (docs/SLAM.md)")
    verify_fine_max_iterations: int = Field(10, ge=1, description="GICP iterations of the fine stage (at most verify_max_iterations; docs/SLAM.md)")
    verify_coarse_fitness_factor: float = Field(1.5, description="refuse a candidate without the fine stage when the coarse stage's fitness exceeds this times the fitness limit (0: off; docs/SLAM.md)")
    prepare_threads: int = Field(1, description="threads for downsampling and covariances of a scan prepared for verification (docs/SLAM.md: more lose on a busy machine)")
    drop_dynamic: bool = Field(True, description="drop car/person/bicyclist and moving-class points before matching")
    scan_cache_size: int = Field(2000, description="prepared scans kept in memory (others are read from the store)")

    # -- back end (GTSAM) -------------------------------------------------------------------
    odom_sigma_t: float = Field(0.1, description="odometry edge translation sigma (m)")
    odom_sigma_r: float = Field(0.01, description="odometry edge rotation sigma (rad)")
    loop_sigma_t: float = Field(0.1, description="loop edge translation sigma (m)")
    loop_sigma_r: float = Field(0.01, description="loop edge rotation sigma (rad)")
    robust_kernel: str = Field("cauchy", description="'cauchy', 'huber' or 'none' on loop edges")
    robust_k: float = Field(1.0, description="kernel width in whitened units")
    prior_sigma: float = Field(1e-4, description="prior fixing each map's anchor keyframe")
    batch_every: int = Field(1000, description="re-optimise in batch (LM) every N keyframes; 0 = only on map joins")
    isam_extra_updates: int = Field(2, description="extra ISAM2 iterations after a loop edge")
    anchor_pose: tuple[float, ...] | None = Field(
        None, description="T_world_keyframe of the first agent's first keyframe as tx,ty,tz,qw,qx,qy,qz (default I)")

    # -- worker loop ------------------------------------------------------------------------
    batch_keyframes: int = Field(50, description="keyframes read per store poll (one revision per batch)")
    poll_interval_s: float = Field(0.2, description="sleep when no new keyframes arrived")
    wake_fallback_s: float = Field(5.0, description="on PostgreSQL the worker wakes on a notification of new keyframes; without one it looks after this long (s)")
    publish_min_t: float = Field(0.005, description="a keyframe pose moving less than this (m) is not re-published")
    publish_min_r: float = Field(0.0005, description="... and rotating less than this (rad)")
