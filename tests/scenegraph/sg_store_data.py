"""Feeding a store with keyframes, observation batches and pose revisions, as ingest and SLAM would."""
from __future__ import annotations

import hashlib
import math
from itertools import count

import numpy as np

from urbansg.core.records import (
    AgentTransformRecord, Box3, DynamicObservationRecord, KeyframePoseRecord, KeyframeRecord,
    ObservationBatchRecord, StaticObservationRecord,
)

_batches = count()


def pose(x=0.0, y=0.0, yaw=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = (x, y)
    return T


def keyframes(agent: str, seqs) -> list[KeyframeRecord]:
    scan = np.zeros((4, 4), dtype="<f4").tobytes()
    return [KeyframeRecord(agent, s, 1.7e9 + s, np.eye(4), 4, scan, None,
                           hashlib.sha256(f"{agent}/{s}".encode()).hexdigest()) for s in seqs]


def static(label: str, center, size=(0.4, 0.4, 1.2)) -> StaticObservationRecord:
    box = Box3(tuple(float(v) for v in center), tuple(size))
    return StaticObservationRecord(label, 0.9, box.center, box, 0, None, "cam0")


def dynamic(instance: int, center, stamp: float, label: str = "car", camera: str = "cam0") -> DynamicObservationRecord:
    return DynamicObservationRecord(instance, camera, label, 0.9, tuple(float(v) for v in center), None, stamp)


def batch(agent: str, seq: int, statics=(), dynamics=()) -> ObservationBatchRecord:
    n = next(_batches)
    digest = hashlib.sha256(f"{agent}/{seq}/{n}".encode()).hexdigest()
    return ObservationBatchRecord(agent, seq, n, tuple(statics), tuple(dynamics), digest)


def publish(store, poses: dict[tuple[str, int], np.ndarray], cause: str = "test", maps: dict | None = None) -> int:
    """A pose revision holding the given keyframe poses (a delta: other keyframes keep theirs); every agent is
    in one map unless ``maps`` (agent -> map id) says otherwise."""
    agents = sorted({a for a, _ in poses} | set(maps or ()))
    return store.write_pose_revision(cause, [AgentTransformRecord(a, (maps or {}).get(a, "map"), np.eye(4))
                                             for a in agents],
                                     [KeyframePoseRecord(a, s, T) for (a, s), T in sorted(poses.items())])


def ingest(store, items) -> None:
    outcomes = store.write_ingest(list(items))
    assert all(o.status.value == "stored" for o in outcomes), outcomes


def polyline_poses(corners, step: float = 2.0) -> list[np.ndarray]:
    """Keyframe poses every ``step`` metres along straight legs between corners (heading along the leg)."""
    out = []
    for (x0, y0), (x1, y1) in zip(corners[:-1], corners[1:]):
        n = max(1, int(round(math.hypot(x1 - x0, y1 - y0) / step)))
        yaw = math.atan2(y1 - y0, x1 - x0)
        out += [pose(x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n, yaw) for k in range(n)]
    (xa, ya), (xb, yb) = corners[-2], corners[-1]
    out.append(pose(xb, yb, math.atan2(yb - ya, xb - xa)))
    return out
