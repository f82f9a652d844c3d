"""Every parameter of the scene-graph algorithms, with the CURB-OSG release values as defaults."""
from __future__ import annotations

from dataclasses import dataclass, field

PAPER_STATIC_CLASSES = ("tree", "traffic sign", "traffic light")


@dataclass(frozen=True)
class RoadParams:
    resample_m: float = 2.0  # trajectories are resampled by arc length first: stops and frame rate do not matter
    disfluency_radius_m: float = 25.0  # path section around each pose (paper: 25 m)
    smoothing_window: int = 6  # moving average over this many resampled poses (paper: 6)
    turn_threshold: float = 0.4  # smoothed disfluency above this = turn point (paper: 0.4)
    min_leg_fraction: float = 0.5  # both legs of the section must be >= this x radius (no turns at path ends)
    dbscan_eps_m: float = 15.0  # paper: 15 m
    dbscan_min_samples: int = 2  # paper: 2 (the point itself counts, as in scikit-learn)
    visit_radius_m: float = 20.0  # a trajectory visits an intersection when it passes within this distance
    match_radius_m: float = 25.0  # an intersection keeps its id when the new centroid is within this distance
    moved_tolerance_m: float = 0.01  # smaller centroid changes are not reported as moves
    road_polyline_step_m: float = 5.0  # spacing of the stored road polylines


@dataclass(frozen=True)
class FusionParams:
    classes: tuple[str, ...] = PAPER_STATIC_CLASSES  # canonical classes that become static objects
    overlap_threshold: float = 0.01  # overlap volume / smaller box volume (paper: 0.01)
    grid_cell_m: float = 8.0  # spatial hash cell for overlap candidates (about a large tree crown)
    min_extent_m: float = 0.05  # box sides are at least this (no zero volumes)
    geometry_tolerance_m: float = 1e-4  # smaller geometry changes are not reported as retransforms
    point_range_tolerance_m: float = 2.5  # static point outliers: |range - median range| above this is dropped


@dataclass(frozen=True)
class TrackParams:
    jump_m: float = 30.0  # a jump of at least this between consecutive observations starts a new track (paper: 30 m)
    parked_motion_m: float = 8.0  # motion extent below this = parked (paper: 8 m)
    link_max_distance_m: float = 30.0  # tracks farther than this from every road/intersection stay unlinked
    intersection_link_radius_m: float = 15.0  # within this of an intersection the track links to it, not a road
    link_samples: int = 20  # positions per track used to find the nearest road


@dataclass(frozen=True)
class EvalParams:
    intersection_match_m: float = 50.0  # paper: nearest reference < 50 m
    intersections_one_to_one: bool = False  # paper protocol: nearest reference, not one-to-one
    object_match_m: float = 2.0  # static objects: same class and ground-plane centre distance below this


@dataclass(frozen=True)
class BuilderParams:
    move_threshold_m: float = 0.05  # a keyframe whose pose moves less (translation) keeps its applied pose
    move_threshold_rad: float = 0.002  # ... and less in rotation (0.002 rad = 6 cm at 30 m range)
    observation_batch: int = 50_000  # observations read per graph revision
    default_box_m: float = 0.5  # side of the box given to a static observation that carries none
    poll_s: float = 1.0  # idle wait of the builder process


@dataclass(frozen=True)
class SceneGraphConfig:
    roads: RoadParams = field(default_factory=RoadParams)
    fusion: FusionParams = field(default_factory=FusionParams)
    tracks: TrackParams = field(default_factory=TrackParams)
    evaluation: EvalParams = field(default_factory=EvalParams)
    builder: BuilderParams = field(default_factory=BuilderParams)
