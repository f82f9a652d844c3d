"""Conversions between numpy/records and wire messages, used by servers and clients alike."""
from __future__ import annotations

import numpy as np

from urbansg.core.records import PoseRevisionRecord
from urbansg.core.config import IngestSettings
from urbansg.v1 import common_pb2, ingest_pb2, transforms_pb2


def transform_message(T: np.ndarray) -> common_pb2.Transform:
    return common_pb2.Transform(matrix=common_pb2.Matrix4(m=np.asarray(T, dtype=np.float64).ravel().tolist()))


def matrix_of(msg: common_pb2.Transform) -> np.ndarray:
    """4x4 of a Transform given as a matrix (what the server sends)."""
    return np.array(msg.matrix.m, dtype=np.float64).reshape(4, 4)


def point_cloud_message(points: np.ndarray, labels: np.ndarray | None = None) -> common_pb2.PointCloud:
    xyzi = np.ascontiguousarray(points, dtype="<f4")
    if xyzi.ndim != 2 or xyzi.shape[1] != 4:
        raise ValueError(f"points must be (N, 4) x, y, z, intensity; got shape {xyzi.shape}")
    cloud = common_pb2.PointCloud(point_count=len(xyzi), xyzi=xyzi.tobytes())
    if labels is not None:
        cloud.labels = np.ascontiguousarray(labels, dtype="<u4").tobytes()
    return cloud


def limits_message(limits: IngestSettings) -> ingest_pb2.IngestLimits:
    return ingest_pb2.IngestLimits(max_points=limits.max_points, max_observations=limits.max_observations,
                                   max_object_points=limits.max_object_points,
                                   max_message_bytes=limits.max_message_bytes,
                                   max_future_s=limits.max_future_s, max_past_s=limits.max_past_s)


def pose_revision_message(revision: PoseRevisionRecord) -> transforms_pb2.PoseGraphRevision:
    return transforms_pb2.PoseGraphRevision(
        revision=revision.revision, created_at=revision.created_at, cause=revision.cause,
        agents=[transforms_pb2.AgentTransform(agent_id=a.agent_id, map_id=a.map_id,
                                              T_world_odom=transform_message(a.T_world_odom))
                for a in revision.agents],
        keyframes=[transforms_pb2.KeyframePose(agent_id=k.agent_id, seq=k.seq,
                                               T_world_keyframe=transform_message(k.T_world_keyframe))
                   for k in revision.keyframes])
