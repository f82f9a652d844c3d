"""The ``scenegraph`` section of the one configuration (urbansg.core.config): every parameter of the scene-graph
algorithms, with the CURB-OSG release values as defaults (``[scenegraph.fusion]`` in the file,
``URBANSG_SCENEGRAPH__FUSION__MIN_KEYFRAMES=3`` in the environment). Frozen dataclasses: the algorithms hash them."""
from __future__ import annotations

from dataclasses import dataclass, field

from pydantic import ConfigDict

_STRICT = ConfigDict(extra="forbid")  # a misspelt key in the file is an error, not ignored

PAPER_STATIC_CLASSES = ("tree", "traffic sign", "traffic light")


@dataclass(frozen=True)
class RoadParams:
    __pydantic_config__ = _STRICT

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
    free_end_min_m: float = 4.0  # a drive must go this far beyond an intersection's visit radius: a dead-end road
    min_free_road_m: float = 50.0  # a drive that visits no intersection is a road when at least this long
    arm_tolerance_deg: float = 30.0  # dead-end pieces leaving one intersection within this angle are one street
    road_merge_m: float = 8.0  # a piece whose vertices lie within this (median) of a road is part of that road
    road_match_m: float = 10.0  # a road keeps its id when it lies along an old one within this (median)


@dataclass(frozen=True)
class FusionParams:
    __pydantic_config__ = _STRICT

    classes: tuple[str, ...] = PAPER_STATIC_CLASSES  # canonical classes that become static objects
    overlap_threshold: float = 0.01  # overlap volume / smaller box volume (paper: 0.01)
    grid_cell_m: float = 8.0  # spatial hash cell for overlap candidates (about a large tree crown)
    min_extent_m: float = 0.05  # box sides are at least this (no zero volumes)
    geometry_tolerance_m: float = 1e-4  # smaller geometry changes are not reported as retransforms
    # -- association across partial views and confusable labels (issue 14) --
    vote_only_classes: tuple[str, ...] = ("pole",)  # fused and voted, never a confirmed object (not a paper class)
    confusable: tuple[tuple[str, ...], ...] = (("tree", "traffic sign", "traffic light", "pole"),)  # may associate
    cross_class_overlap: float = 0.5  # different classes link only when this much of the smaller box is shared
    link_distance_m: tuple[tuple[str, float], ...] = (("tree", 1.0), ("traffic sign", 1.0), ("traffic light", 1.0),
                                                     ("pole", 1.5))  # same class: ground-plane centres this close link
    link_gap_m: tuple[tuple[str, float], ...] = ()  # same class: footprints this close link (off: docs/RESULTS.md)
    # -- evidence before an object is believed --
    min_keyframes: int = 2  # confirmed only when observed from at least this many keyframes ...
    min_existence: float = 0.7  # ... and its existence score (noisy-or of each keyframe's best score) reaches this
    max_footprint_m: tuple[tuple[str, float], ...] = (("tree", 7.0), ("traffic sign", 2.0), ("traffic light", 2.0),
                                                      ("pole", 2.0))  # a longer fused footprint side: not this class
    min_footprint_m: tuple[tuple[str, float], ...] = (("tree", 0.3),)  # a thinner footprint: not this class
    min_detection_ratio: float = 0.3  # ... and its keyframes are this share of those that could have seen it (0: off)
    look_distance_m: float = 15.0  # a keyframe this close (ground plane, same map) could have seen it ...
    bearing_sectors: int = 24  # ... if the bearing's sector is one where its agent has made some observation
    # -- boxes from all observed points --
    box_from_points: bool = True  # object box = minimum-area box of every member's points (world frame)
    max_points_per_observation: int = 400  # evenly thinned beyond this (memory; the box barely changes)
    point_trim_fraction: float = 0.0  # share of the union's points trimmed at each end of each box axis

    @property
    def fused_classes(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys((*self.classes, *self.vote_only_classes)))

    def group_of(self, cls: str) -> str:
        """Association group: classes of one confusable group may link (strictly); others never."""
        for i, group in enumerate(self.confusable):
            if cls in group:
                return f"group{i}"
        return cls

    def max_footprint(self, cls: str) -> float:
        return dict(self.max_footprint_m).get(cls, float("inf"))

    def min_footprint(self, cls: str) -> float:
        return dict(self.min_footprint_m).get(cls, 0.0)

    def link_distance(self, cls: str) -> float:
        return dict(self.link_distance_m).get(cls, 0.0)

    def link_gap(self, cls: str) -> float:
        return dict(self.link_gap_m).get(cls, 0.0)


@dataclass(frozen=True)
class TrackParams:
    __pydantic_config__ = _STRICT

    jump_m: float = 30.0  # a jump of at least this between consecutive observations starts a new track (paper: 30 m)
    parked_motion_m: float = 8.0  # motion extent below this = parked (paper: 8 m)
    motion_trim_fraction: float = 0.2  # positions farthest from the median left out of the motion extent
    link_max_distance_m: float = 30.0  # tracks farther than this from every road (any kind)/intersection stay unlinked
    intersection_link_radius_m: float = 15.0  # within this of an intersection the track links to it, not a road
    link_samples: int = 20  # positions per track used to find the nearest road


@dataclass(frozen=True)
class EvalParams:
    __pydantic_config__ = _STRICT

    intersection_match_m: float = 50.0  # paper: nearest reference < 50 m
    intersections_one_to_one: bool = False  # paper protocol: nearest reference, not one-to-one
    object_match_m: float = 2.0  # static objects: same class and ground-plane centre distance below this


@dataclass(frozen=True)
class BuilderParams:
    __pydantic_config__ = _STRICT

    move_threshold_m: float = 0.05  # a keyframe whose pose moves less (translation) keeps its applied pose
    move_threshold_rad: float = 0.002  # ... and less in rotation (0.002 rad = 6 cm at 30 m range)
    observation_batch: int = 50_000  # observations read per graph revision
    default_box_m: float = 0.5  # side of the box given to a static observation that carries none
    poll_s: float = 1.0  # idle wait of the builder process
    wake_fallback_s: float = 5.0  # on PostgreSQL it wakes on notifications; without one it looks after this long


@dataclass(frozen=True)
class SceneGraphConfig:
    __pydantic_config__ = _STRICT

    roads: RoadParams = field(default_factory=RoadParams)
    fusion: FusionParams = field(default_factory=FusionParams)
    tracks: TrackParams = field(default_factory=TrackParams)
    evaluation: EvalParams = field(default_factory=EvalParams)
    builder: BuilderParams = field(default_factory=BuilderParams)
