"""The per-vehicle pipeline: one ``process(frame)`` call per LiDAR frame.

preprocess -> odometry -> keyframe? -> perception (detector per camera, projection onto the LiDAR
points, tracking of dynamic classes) -> sink (keyframes, then observation batches that refer to them).

Static objects are observed in keyframes (in the keyframe's frame). Dynamic objects are tracked on
every frame (``perception.every_n_frames``) and each sighting is expressed in the latest keyframe's
frame through the odometry, so the server sees tracks at the frame rate. Frames whose odometry
failed never become keyframes (their pose is only a prediction).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from agent.config import AgentConfig
from agent.detectors.base import Detector
from agent.geometry import inverse
from agent.keyframes import Keyframe, KeyframeSelector
from agent.odometry import LidarOdometry, OdometryResult
from agent.preprocess import PreprocessedScan, preprocess
from agent.projection import ObjectObservation, observe, project_cloud, transformed
from agent.sink import DynamicSighting, Sink
from agent.tracking import ByteTracker
from agent.vocabulary import Role, role_of, semantic_class_of
from datasets.base import Frame


@dataclass(frozen=True)
class StageTimes:
    preprocess_s: float
    odometry_s: float
    perception_s: float


@dataclass(frozen=True)
class FrameResult:
    index: int
    stamp: float
    T_odom_lidar: np.ndarray
    odometry: OdometryResult
    keyframe_seq: int | None  # set when this frame became a keyframe
    static: tuple[ObjectObservation, ...]  # in the frame's own LiDAR frame
    dynamic: tuple[ObjectObservation, ...]  # with track ids, in the frame's own LiDAR frame
    n_points: int  # after preprocessing
    times: StageTimes


class AgentPipeline:
    def __init__(self, config: AgentConfig | None = None, detector: Detector | None = None,
                 sink: Sink | None = None) -> None:
        self.config = config or AgentConfig()
        self.detector = detector
        self.sink = sink
        self.odometry = LidarOdometry(self.config.odometry, self.config.preprocess.voxel_size_m)
        self.selector = KeyframeSelector(self.config.keyframes)
        self.trackers: dict[str, ByteTracker] = {}
        self._keyframe: tuple[int, np.ndarray] | None = None  # (seq, T_odom_keyframe)
        self._next_batch = 0
        self._frames = 0

    def process(self, frame: Frame) -> FrameResult:
        t0 = time.perf_counter()
        scan = preprocess(frame.points, self.config.preprocess)
        t1 = time.perf_counter()
        odo = self.odometry.update(scan.voxels, frame.stamp, scan.tree)
        t2 = time.perf_counter()
        is_keyframe = odo.ok and self.selector.is_keyframe(odo.T_odom_lidar, frame.stamp)
        static, dynamic = (), ()
        every = max(self.config.perception.every_n_frames, 1)
        if self.detector is not None and (is_keyframe or self._frames % every == 0):
            static, dynamic = self._perceive(frame, scan, static_wanted=is_keyframe
                                             or not self.config.perception.static_on_keyframes_only)
        seq = self._emit_keyframe(frame, scan, odo.T_odom_lidar, static + dynamic) if is_keyframe else None
        self._emit_observations(odo.T_odom_lidar, frame.stamp, static, dynamic)
        t3 = time.perf_counter()
        self._frames += 1
        return FrameResult(frame.index, frame.stamp, odo.T_odom_lidar, odo, seq, static, dynamic, len(scan.points),
                           StageTimes(t1 - t0, t2 - t1, t3 - t2))

    def _perceive(self, frame: Frame, scan: PreprocessedScan, static_wanted: bool):
        perception, static, dynamic = self.config.perception, [], []
        for camera in frame.cameras:
            detections = self.detector.detect(frame, camera, perception.prompts)
            if not detections:
                continue
            projection = project_cloud(scan.cropped, camera, self.config.projection.min_depth_m)
            movers = [d for d in detections if role_of(d.label) is Role.DYNAMIC]
            tracker = self.trackers.setdefault(camera.camera_id, ByteTracker(self.config.tracking))
            for tracked in tracker.update(movers):
                obs = observe(tracked.detection, projection, scan.cropped, self.config.projection)
                if obs is not None:
                    dynamic.append(replace(obs, track_id=tracked.track_id))
            if static_wanted:
                for det in detections:
                    if role_of(det.label) is Role.STATIC and det.score >= perception.min_score:
                        obs = observe(det, projection, scan.cropped, self.config.projection)
                        if obs is not None:
                            static.append(obs)
        return tuple(static), tuple(dynamic)

    def _emit_keyframe(self, frame: Frame, scan: PreprocessedScan, T_odom_lidar: np.ndarray,
                       observations: tuple[ObjectObservation, ...]) -> int:
        seq = self.selector.accept(T_odom_lidar, frame.stamp)
        points, labels = scan.points, None
        if self.config.perception.semantic_labels and self.detector is not None:
            labels = point_labels(scan, observations)
        if self.config.perception.remove_dynamic_points:
            keep = np.ones(len(points), bool)
            for obs in observations:
                if obs.role is Role.DYNAMIC:
                    voxels = scan.voxel_of_cropped[obs.point_index]
                    keep[voxels[voxels >= 0]] = False
            points, labels = points[keep], (labels[keep] if labels is not None else None)
        self._keyframe, self._next_batch = (seq, T_odom_lidar.copy()), 0
        if self.sink is not None:
            self.sink.keyframe(Keyframe(seq, frame.index, frame.stamp, T_odom_lidar.copy(), points, labels))
        return seq

    def _emit_observations(self, T_odom_lidar: np.ndarray, stamp: float, static, dynamic) -> None:
        if self._keyframe is None or not (static or dynamic):
            return
        seq, T_odom_keyframe = self._keyframe
        T_keyframe_lidar = inverse(T_odom_keyframe) @ T_odom_lidar
        same = np.allclose(T_keyframe_lidar, np.eye(4))
        move = (lambda o: o) if same else (lambda o: transformed(o, T_keyframe_lidar))
        sightings = [DynamicSighting(move(o), o.track_id, stamp) for o in dynamic]
        if self.sink is not None:
            self.sink.observations(seq, self._next_batch, [move(o) for o in static], sightings)
        self._next_batch += 1


def point_labels(scan: PreprocessedScan, observations) -> np.ndarray:
    """Per keyframe point: SemanticKITTI class | (observation number + 1) << 16 for points of
    observed objects, 0 elsewhere (instance numbers are per keyframe)."""
    labels = np.zeros(len(scan.points), np.uint32)
    for number, obs in enumerate(observations):
        voxels = scan.voxel_of_cropped[obs.point_index]
        labels[voxels[voxels >= 0]] = np.uint32(semantic_class_of(obs.label)) | np.uint32((number + 1) << 16)
    return labels
