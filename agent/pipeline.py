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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from urbansg.core.agent_config import AgentConfig
from agent.detectors.base import Detector
from agent.keyframes import Keyframe, KeyframeSelector
from agent.odometry import LidarOdometry, OdometryResult
from agent.preprocess import PreprocessedScan, preprocess
from agent.projection import ObjectObservation, observe, project_cloud, transformed
from agent.sink import DynamicSighting, Sink
from agent.tracking import ByteTracker, rotation_homography
from agent.tracks3d import Sighting2D, Tracker3D
from agent.vocabulary import Role, role_of, semantic_class_of
from urbansg.sources.base import Frame
from urbansg.core.geometry import inverse, transform_points


@dataclass(frozen=True)
class StageTimes:
    """Per stage: wall time, and CPU time of the thread that ran it (``time.thread_time``; small_gicp's
    extra OpenMP threads are not in it). With the perception worker, perception overlaps odometry, so
    the stages' wall times add up to more than the frame took (``frame_s``)."""

    preprocess_s: float
    odometry_s: float
    perception_s: float
    preprocess_cpu_s: float = 0.0
    odometry_cpu_s: float = 0.0
    perception_cpu_s: float = 0.0
    frame_s: float = 0.0


@dataclass(frozen=True)
class FrameResult:
    index: int
    stamp: float
    T_odom_lidar: np.ndarray
    odometry: OdometryResult
    keyframe_seq: int | None  # set when this frame became a keyframe
    static: tuple[ObjectObservation, ...]  # in the frame's own LiDAR frame
    dynamic: tuple[ObjectObservation, ...]  # with track ids, in the frame's own LiDAR frame
    n_points: int  # voxels after preprocessing (outliers included: they are only removed from keyframe scans)
    times: StageTimes


@dataclass(frozen=True)
class _Seen:
    """Detection and projection of one frame, and the 3-D observation of every dynamic detection:
    all that can run before the odometry is known (tracking waits for it: it compensates rotation)."""

    cameras: tuple  # (camera, detections, CameraProjection | None, {detection index: observation}) per camera
    wall_s: float
    cpu_s: float


class AgentPipeline:
    def __init__(self, config: AgentConfig | None = None, detector: Detector | None = None,
                 sink: Sink | None = None) -> None:
        self.config = config or AgentConfig()
        self.detector = detector
        self.sink = sink
        self.odometry = LidarOdometry(self.config.odometry, self.config.preprocess.voxel_size_m)
        self.selector = KeyframeSelector(self.config.keyframes)
        self.trackers: dict[str, ByteTracker] = {}
        self.tracker3d = Tracker3D(self.config.tracks3d) if self.config.tracks3d.enabled else None
        self._T_odom_tracked: dict[str, np.ndarray] = {}  # camera -> pose of its tracker's last update
        self._keyframe: tuple[int, np.ndarray] | None = None  # (seq, T_odom_keyframe)
        self._next_batch = 0
        self._frames = 0
        self._worker: ThreadPoolExecutor | None = None

    def close(self) -> None:
        """Stops the perception worker thread (if one was started)."""
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def process(self, frame: Frame) -> FrameResult:
        t0, c0 = time.perf_counter(), time.thread_time()
        scan = preprocess(frame.points, self.config.preprocess)
        t1, c1 = time.perf_counter(), time.thread_time()
        every = max(self.config.perception.every_n_frames, 1)
        scheduled = self.detector is not None and self._frames % every == 0
        pending = None
        if scheduled and self.config.perception.worker_thread:
            # numpy, OpenCV and small_gicp release the GIL: perception and odometry share the cores
            if self._worker is None:
                self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="agent-perception")
            pending = self._worker.submit(self._see, frame, scan)
        try:
            odo = self.odometry.update(scan.voxels, frame.stamp, scan.tree if not self.config.preprocess.lazy_outliers
                                       else None)
            t2, c2 = time.perf_counter(), time.thread_time()
        finally:
            seen = pending.result() if pending is not None else None  # never leave the worker running on error
        t_joined = time.perf_counter()
        is_keyframe = odo.ok and self.selector.is_keyframe(odo.T_odom_lidar, frame.stamp)
        if seen is None and self.detector is not None and (scheduled or is_keyframe):
            seen = self._see(frame, scan)
        static, dynamic = (), ()
        if seen is not None:
            dynamic = self._track(seen, odo.T_odom_lidar, frame.stamp)
            if is_keyframe or not self.config.perception.static_on_keyframes_only:
                static = self._static(seen, scan)
        seq = self._emit_keyframe(frame, scan, odo.T_odom_lidar, static + dynamic) if is_keyframe else None
        self._emit_observations(odo.T_odom_lidar, frame.stamp, static, dynamic)
        t3, c3 = time.perf_counter(), time.thread_time()
        self._frames += 1
        # perception = its worker's own time + what ran here after odometry (waiting for the worker excluded)
        worker_wall, worker_cpu = (seen.wall_s, seen.cpu_s) if pending is not None else (0.0, 0.0)
        waited = t_joined - t2
        return FrameResult(frame.index, frame.stamp, odo.T_odom_lidar, odo, seq, static, dynamic, len(scan.voxels),
                           StageTimes(t1 - t0, t2 - t1, t3 - t2 - waited + worker_wall,
                                      c1 - c0, c2 - c1, c3 - c2 + worker_cpu, t3 - t0))

    def _see(self, frame: Frame, scan: PreprocessedScan) -> _Seen:
        """Detector per camera, projection of the scan into it, observations of the dynamic detections."""
        t0, c0 = time.perf_counter(), time.thread_time()
        cameras = []
        for camera in frame.cameras:
            detections = self.detector.detect(frame, camera, self.config.perception.prompts)
            projection = project_cloud(scan.cropped, camera, self.config.projection.min_depth_m) if detections else None
            movers = {i: observe(d, projection, scan.cropped, self.config.projection)
                      for i, d in enumerate(detections) if role_of(d.label) is Role.DYNAMIC}
            cameras.append((camera, detections, projection, movers))
        return _Seen(tuple(cameras), time.perf_counter() - t0, time.thread_time() - c0)

    def _track(self, seen: _Seen, T_odom_lidar: np.ndarray, stamp: float) -> tuple[ObjectObservation, ...]:
        """Per-camera tracking of the dynamic detections, with the camera's rotation since the tracker's
        last update compensated (from the odometry), then one 3-D track per object across cameras."""
        dynamic = []
        for camera, detections, _, movers in seen.cameras:
            tracker = self.trackers.setdefault(camera.camera_id, ByteTracker(self.config.tracking))
            H = None
            T_before = self._T_odom_tracked.get(camera.camera_id)
            if T_before is not None:
                T_lidar_camera = camera.T_lidar_camera
                T_before_now = inverse(T_lidar_camera) @ inverse(T_before) @ T_odom_lidar @ T_lidar_camera
                H = rotation_homography(camera.intrinsics.K, T_before_now[:3, :3].T)
            self._T_odom_tracked[camera.camera_id] = T_odom_lidar
            order = list(movers)
            for tracked in tracker.update([detections[i] for i in order], H):
                obs = movers[order[tracked.index]]
                if obs is not None:
                    dynamic.append(replace(obs, track_id=tracked.track_id))
        return self._track3d(dynamic, T_odom_lidar, stamp)

    def _track3d(self, dynamic: list, T_odom_lidar: np.ndarray, stamp: float) -> tuple[ObjectObservation, ...]:
        """The 2-D tracks of all cameras bound to 3-D tracks (agent.tracks3d), sent under one camera id."""
        if self.tracker3d is None or not dynamic:
            return tuple(dynamic)
        centres_odom = transform_points(T_odom_lidar, np.array([o.center for o in dynamic]))
        sightings = [Sighting2D(o.camera_id, int(o.track_id), o.kind or o.label, c) for o, c in zip(dynamic, centres_odom)]
        ids = self.tracker3d.update(stamp, sightings)
        camera = self.config.tracks3d.camera_id
        return tuple(replace(o, track_id=t, camera_id=camera) for o, t in zip(dynamic, ids) if t is not None)

    def _static(self, seen: _Seen, scan: PreprocessedScan) -> tuple[ObjectObservation, ...]:
        static = []
        for _, detections, projection, _ in seen.cameras:
            for det in detections:
                if role_of(det.label) is Role.STATIC and det.score >= self.config.perception.min_score:
                    obs = observe(det, projection, scan.cropped, self.config.projection)
                    if obs is not None:
                        static.append(obs)
        return tuple(static)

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
