"""The ``agent`` section of the one configuration (urbansg.core.config): ``[agent.odometry]`` in the file,
``URBANSG_AGENT__ODOMETRY__NUM_THREADS=1`` in the environment. Defaults follow ../shared/REFERENCE.md section 1;
why each value is what it is: docs/AGENT.md.
"""
from __future__ import annotations

import json
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class PreprocessConfig(BaseModel):
    min_range_m: float = Field(2.0, description="drop returns closer than this (the ego vehicle)")
    max_range_m: float = Field(70.0, description="range cut (REFERENCE: 70 m)")
    voxel_size_m: float = Field(0.2, description="voxel grid for the keyframe scan and odometry (REFERENCE: 0.2 m)")
    outlier_neighbors: int = Field(8, description="k for statistical outlier removal (0 disables it)")
    outlier_std_ratio: float = Field(3.0, description="drop voxels whose mean k-NN distance exceeds mean + ratio * std")
    num_threads: int = Field(1, description="k-d tree threads of outlier removal")
    lazy_outliers: bool = Field(True, description="outlier removal only for scans that become keyframes (false: every scan, the previous pipeline)")


class OdometryConfig(BaseModel):
    target: Literal["keyframe", "local_map"] = Field(
        "keyframe", description="register to the last odometry keyframe's scan, or to a VGICP voxel map of recent scans")
    registration_type: Literal["GICP", "VGICP"] = Field("GICP", description="keyframe target: GICP (paper) or VGICP")
    local_map_horizon: int = Field(30, description="local map: voxels not refreshed by the last this-many scans are dropped")
    vgicp_voxel_m: float = Field(1.0, description="VGICP voxel size")
    voxel_size_m: float = Field(0.5, description="registration grid: the preprocessed voxels are averaged again on this coarser grid before covariances and GICP (0: register the preprocessing grid itself)")
    num_neighbors: int = Field(14, description="neighbours for covariance estimation on the registration grid (use 20 on a 0.2 m grid)")
    max_correspondence_m: float = Field(1.0, description="GICP correspondence gate")
    max_iterations: int = Field(30, description="GICP iterations")
    num_threads: int = Field(1, description="small_gicp threads (1: perception runs on the other core)")
    # target refresh (REFERENCE odometry keyframes: 4 m / 0.15 rad / 3 s); 0/0/0 is pure scan-to-scan
    target_distance_m: float = Field(4.0, description="replace the registration target after this much travel")
    target_angle_rad: float = Field(0.15, description="... or this much rotation")
    target_interval_s: float = Field(3.0, description="... or this much time")
    min_inlier_ratio: float = Field(0.1, description="fewer inliers (fraction of source points) = failed frame")
    max_correction_m: float = Field(1.5, description="a result further than this from the prediction = failed frame")
    max_correction_rad: float = Field(0.3, description="... or rotated further than this")
    retarget_after_failures: int = Field(3, description="consecutive failures after which the current scan becomes the target")
    # robustness (see agent/odometry.py): a wide retry when the registration lost track, and the prediction
    # along directions the scene does not constrain
    lost_inlier_fraction: float = Field(0.7, description="an inlier ratio below this fraction of the recent median means the registration lost track: retry wide")
    wide_voxel_m: float = Field(1.0, description="wide retry: register on this coarse grid first ...")
    wide_correspondence_m: float = Field(3.0, description="... with this correspondence gate, then refine on the registration grid (0: no retry)")
    degenerate_eigenvalue: float = Field(10.0, description="Hessian eigen-directions weaker than this per inlier keep the constant-velocity prediction (0: off)")


class KeyframeConfig(BaseModel):
    distance_m: float = Field(8.0, description="new pose-graph keyframe after this much travel (REFERENCE: 8 m)")
    angle_rad: float = Field(1.0, description="... or this much rotation (REFERENCE: 1 rad)")
    interval_s: float = Field(0.0, description="... or this much time (0: no time trigger, so a parked car adds none)")


class ProjectionConfig(BaseModel):
    min_depth_m: float = Field(1.0, description="points nearer to the camera are ignored")
    range_margin_m: float = Field(2.5, description="keep points within this of the median range ...")
    range_margin_by_kind_m: dict[str, float] = Field(
        default_factory=lambda: {"pole": 0.6, "traffic sign": 0.6, "traffic light": 1.0, "pedestrian": 1.0,
                                 "cyclist": 1.5, "car": 3.5, "tree": 3.0},
        description="... per kind: about the largest depth extent an object of that kind shows")
    range_margin_rel: float = Field(0.05, description="... or within this fraction of it, whichever is larger")
    box_core_fraction: float = Field(0.5, description="box-only detections: median range from this central part")
    cluster_radius_m: float = Field(1.0, description="density step: keep the largest cluster linked at this radius")
    min_points: int = Field(5, description="fewer inlier points: no 3-D observation")
    min_static_height_m: float = Field(0.3, description="static objects stand up: flatter point sets are ground patches")
    planar_thickness_m: float = Field(0.25, description="a static point set thinner than this ...")
    planar_extent_m: float = Field(2.0, description="... and wider than this in its middle dimension is a wall, not an object")
    max_object_points: int = Field(5000, description="object points sent per observation (subsampled beyond)")


class TrackingConfig(BaseModel):
    high_score: float = Field(0.5, description="ByteTrack: first association round and new tracks")
    low_score: float = Field(0.1, description="ByteTrack: second round (recovers occluded objects)")
    match_iou: float = Field(0.3, description="minimum IoU between a predicted track box and a detection")
    min_gate_px: float = Field(15.0, description="without IoU, centres closer than max(this, box diagonal) may match (small boxes)")
    max_misses: int = Field(10, description="frames a lost track is kept for re-association")
    min_hits: int = Field(2, description="detections before a track is reported")


class Tracking3DConfig(BaseModel):
    enabled: bool = Field(True, description="one 3-D track per object across cameras and 2-D identity switches (agent/tracks3d.py); false: the 2-D tracks are sent")
    gate_m: float = Field(2.5, description="an unbound 2-D track joins a 3-D track of its class predicted this close (ground plane)")
    rebind_m: float = Field(5.0, description="a bound 2-D track farther than this from its 3-D track's prediction ...")
    max_speed_mps: float = Field(15.0, description="... plus this speed times the time since the 3-D track's last update is bound anew")
    max_age_s: float = Field(2.0, description="a 3-D track not seen for this long ends")
    min_hits: int = Field(2, description="a 3-D track is sent from its n-th frame with a sighting on")
    velocity_window_s: float = Field(1.0, description="a 3-D track's velocity: least-squares slope of its positions over this long")
    camera_id: str = Field("3d", description="the camera id sent with 3-D tracks (the server keys a track by agent, camera and id)")


class PerceptionConfig(BaseModel):
    prompts: list[str] = Field(default_factory=lambda: ["car", "cyclist", "pedestrian", "tree", "pole", "traffic sign",
                                                         "traffic light"], description="open-vocabulary text prompts")
    min_score: float = Field(0.3, description="detections below this score are not used for static objects")
    worker_thread: bool = Field(True, description="detect, project and track in a worker thread while odometry runs (false: one after the other)")
    every_n_frames: int = Field(1, description="run perception and tracking on every n-th frame (1 = all)")
    static_on_keyframes_only: bool = Field(True, description="static objects only from keyframes (dynamic: every frame)")
    semantic_labels: bool = Field(True, description="send per-point semantic labels with keyframe scans")
    remove_dynamic_points: bool = Field(False, description="drop dynamic-object points from keyframe scans")


class AgentConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    preprocess: PreprocessConfig = PreprocessConfig()
    odometry: OdometryConfig = OdometryConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    projection: ProjectionConfig = ProjectionConfig()
    tracking: TrackingConfig = TrackingConfig()
    tracks3d: Tracking3DConfig = Tracking3DConfig()
    perception: PerceptionConfig = PerceptionConfig()


def dump_config(config: AgentConfig) -> str:
    return json.dumps(json.loads(config.model_dump_json()), indent=2, sort_keys=True)
