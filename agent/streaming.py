"""The gRPC side of the agent: pipeline output -> ``ingest.client.AgentClient`` messages.

Source time -> epoch time: the server accepts keyframe stamps in [now - 10 years, now + 300 s],
but simulator and KITTI clocks start near 0 s. The agent adds one offset, chosen at start
(``choose_time_offset``): the first frame is placed ``expected_duration`` in the past, so even a
replay that runs faster than real time never produces stamps in the future. Pass the same
``--time-offset`` to several agents to keep their clocks consistent with each other.
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from agent.keyframes import Keyframe
from agent.projection import ObjectObservation
from agent.sink import DynamicSighting
from ingest.client import AgentClient
from urbansg.core.geometry import yaw_quaternion
from urbansg.v1 import common_pb2, ingest_pb2

MAX_LABEL_CHARS = 200


def choose_time_offset(first_stamp: float, expected_duration_s: float, now: float | None = None) -> float:
    """Offset to add to source stamps: the first frame lands ``expected_duration_s`` before now."""
    return (time.time() if now is None else now) - expected_duration_s - first_stamp


def box_message(obs: ObjectObservation) -> common_pb2.Box3D:
    w, x, y, z = yaw_quaternion(obs.yaw)
    return common_pb2.Box3D(center=_vector(obs.center), size=_vector(obs.size),
                            orientation=common_pb2.Quaternion(w=w, x=x, y=y, z=z))


def static_message(obs: ObjectObservation, max_points: int, rng: np.random.Generator) -> ingest_pb2.StaticObservation:
    points = obs.points
    if len(points) > max_points:  # the server caps object points; a random subset keeps the shape
        points = points[np.sort(rng.choice(len(points), max_points, replace=False))]
    xyzi = np.zeros((len(points), 4), "<f4")
    xyzi[:, :3] = points
    return ingest_pb2.StaticObservation(
        label=obs.label[:MAX_LABEL_CHARS], score=float(np.clip(obs.score, 0.0, 1.0)), box=box_message(obs),
        points=common_pb2.PointCloud(point_count=len(xyzi), xyzi=xyzi.tobytes()), camera_id=obs.camera_id)


def dynamic_message(sighting: DynamicSighting, time_offset_s: float) -> ingest_pb2.DynamicObservation:
    obs = sighting.observation
    return ingest_pb2.DynamicObservation(
        track_instance_id=sighting.track_id, camera_id=obs.camera_id, label=obs.label[:MAX_LABEL_CHARS],
        score=float(np.clip(obs.score, 0.0, 1.0)), centroid=_vector(obs.centroid), box=box_message(obs),
        stamp=sighting.stamp + time_offset_s)


def _vector(v) -> common_pb2.Vector3:
    return common_pb2.Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


class GrpcSink:
    """Queues keyframes and observation batches on an AgentClient (bounded queue, acks, resend)."""

    def __init__(self, client: AgentClient, time_offset_s: float, max_object_points: int = 5000,
                 max_observations: int = 1000) -> None:
        self.client = client
        self.time_offset_s = time_offset_s
        self.max_object_points = max_object_points
        self.max_observations = max_observations
        self._rng = np.random.default_rng(0)

    def keyframe(self, keyframe: Keyframe) -> None:
        self.client.send_keyframe(keyframe.seq, keyframe.stamp + self.time_offset_s, keyframe.T_odom_keyframe,
                                  keyframe.points, keyframe.labels)

    def observations(self, keyframe_seq: int, batch: int, static: Sequence[ObjectObservation],
                     dynamic: Sequence[DynamicSighting]) -> None:
        statics = [static_message(o, self.max_object_points, self._rng) for o in static][: self.max_observations]
        dynamics = [dynamic_message(s, self.time_offset_s) for s in dynamic][: self.max_observations - len(statics)]
        self.client.send_observations(keyframe_seq, batch, static=statics, dynamic=dynamics)
