"""The map layer: one node per keyframe at its optimised pose, with a summary of its semantic point cloud.

The points themselves stay in the keyframe rows (they are the agents' downsampled scans with per-point
SemanticKITTI labels); a keyframe node says where that cloud sits in the world as of a graph revision.
Edges: 'odometry' between consecutive keyframes of an agent, 'loop' for the SLAM worker's accepted loop
closures. ``semantic_cloud`` assembles the world-frame semantic point cloud from keyframes and poses.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from urbansg.core.classes import CLASS_NAMES, unpack_labels
from urbansg.core.records import LoopEdge
from urbansg.core.scene import KeyframeAttributes, attributes_dict

KeyframeKey = tuple[str, int]  # (agent_id, seq)


@dataclass(frozen=True)
class KeyframeInfo:
    key: KeyframeKey
    stamp: float
    n_points: int
    semantic_points: dict[str, int]  # class name -> points of that class in the keyframe's scan (empty: unlabelled)


@dataclass
class MapLayerState:
    """Node ids of the map layer and its edges, mirrored from the store."""
    node_of: dict[KeyframeKey, int] = field(default_factory=dict)
    seqs: dict[str, list[int]] = field(default_factory=dict)  # agent -> sorted seqs that have a node
    odometry_edge: dict[KeyframeKey, tuple[int, int]] = field(default_factory=dict)  # from key -> (edge id, to seq)
    loops: set[int] = field(default_factory=set)  # loop edge ids already in the graph
    pending_loops: dict[int, LoopEdge] = field(default_factory=dict)  # loops whose keyframes have no node yet


def semantic_histogram(labels: bytes | None) -> dict[str, int]:
    """Points per class name of a scan's packed label words (SemanticKITTI: low 16 bits = class)."""
    if not labels:
        return {}
    semantic, _ = unpack_labels(np.frombuffer(labels, dtype="<u4"))
    ids, counts = np.unique(semantic, return_counts=True)
    return {CLASS_NAMES.get(int(i), f"class-{int(i)}"): int(c) for i, c in zip(ids, counts)}


def keyframe_fields(info: KeyframeInfo, T_world_keyframe: np.ndarray) -> tuple[tuple, dict]:
    """(position, attributes) of a keyframe node; the orientation travels as a quaternion (x, y, z, w)."""
    qx, qy, qz, qw = Rotation.from_matrix(T_world_keyframe[:3, :3]).as_quat()
    position = tuple(float(v) for v in T_world_keyframe[:3, 3])
    attributes = KeyframeAttributes(info.key[0], int(info.key[1]), float(info.stamp), int(info.n_points),
                                    (float(qx), float(qy), float(qz), float(qw)), dict(info.semantic_points))
    return position, attributes_dict(attributes)


def pose_of_node(position, attributes: KeyframeAttributes) -> np.ndarray:
    """T_world_keyframe back from a keyframe node's position and quaternion."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(attributes.quaternion_xyzw).as_matrix()
    T[:3, 3] = position
    return T


def neighbours(seqs: list[int], seq: int) -> tuple[int | None, int | None]:
    """The nearest seqs below and above ``seq`` in a sorted list that does not contain it."""
    i = bisect.bisect_left(seqs, seq)
    return (seqs[i - 1] if i > 0 else None), (seqs[i] if i < len(seqs) else None)


def semantic_cloud(scans, voxel_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World-frame points (N, 3) float64 and class ids (N,) from (T_world_keyframe, xyzi bytes, labels bytes).

    Unlabelled scans give class 0. ``voxel_m`` keeps one point per voxel and class (the first seen).
    """
    xyz_parts, cls_parts = [], []
    for T_world_keyframe, xyzi, labels in scans:
        points = np.frombuffer(xyzi, dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)
        xyz_parts.append(points @ T_world_keyframe[:3, :3].T + T_world_keyframe[:3, 3])
        cls_parts.append(unpack_labels(np.frombuffer(labels, dtype="<u4"))[0] if labels
                         else np.zeros(len(points), np.uint32))
    if not xyz_parts:
        return np.zeros((0, 3)), np.zeros(0, np.uint32)
    xyz, cls = np.vstack(xyz_parts), np.concatenate(cls_parts)
    if voxel_m:
        cells = np.column_stack([np.floor(xyz / voxel_m).astype(np.int64), cls.astype(np.int64)])
        _, first = np.unique(cells, axis=0, return_index=True)
        keep = np.sort(first)
        xyz, cls = xyz[keep], cls[keep]
    return xyz, cls
