"""Protobuf messages -> store records, refusing anything malformed with the field it concerns.

Pure functions: no gRPC, no SQL. Every check raises urbansg.core.errors.ValidationError naming the
dotted field path, so the servicer can answer INVALID_ARGUMENT / RESOURCE_EXHAUSTED / OUT_OF_RANGE.
Whatever passes here must also fit the store (integer column widths, text without NUL), so that a store
error on an ingest write means the store is in trouble, not the message.
"""
from __future__ import annotations

import hashlib
import math
import re
import struct

import numpy as np

from urbansg.core.records import (
    Box3, DynamicObservationRecord, KeyframeRecord, ObservationBatchRecord, StaticObservationRecord,
)
from urbansg.core.config import IngestSettings
from urbansg.core.errors import ValidationError
from urbansg.core.geometry import matrix_from_tq, rotation_error

# Always used with fullmatch: "^...$" with match() also accepts a trailing "\n", a distinct agent in the store.
AGENT_ID = re.compile(r"[A-Za-z0-9_.-]{1,64}")
MAX_INT32 = (1 << 31) - 1  # sa.Integer columns (batch, n_points, n_static, n_dynamic, idx)
MAX_INT64 = (1 << 63) - 1  # sa.BigInteger columns (seq, keyframe_seq, track_instance_id)
MAX_DESCRIPTION_CHARS = 1000
QUATERNION_TOLERANCE = 1e-6


def check_agent_id(value: str, field: str) -> str:
    if not AGENT_ID.fullmatch(value):
        raise ValidationError(field, f"{value!r} is not 1-64 characters of A-Z a-z 0-9 _ . -")
    return value


def _check_int(value: int, field: str, largest: int, column: str) -> int:
    # the wire types are unsigned and wider than the signed columns: PostgreSQL's binary COPY would wrap
    # 2^31 to -2^31 and DuckDB would fail the whole transaction, so refuse it here, naming the field
    if value > largest:
        raise ValidationError(field, f"{value} exceeds {largest}, the largest the store holds ({column})")
    return value


def _check_int64(value: int, field: str) -> int:
    return _check_int(value, field, MAX_INT64, "64-bit signed")


def _check_int32(value: int, field: str) -> int:
    return _check_int(value, field, MAX_INT32, "32-bit signed")


def check_text(value: str, field: str) -> str:
    """Text the store can hold: PostgreSQL refuses NUL in text (DuckDB stores it; refused on both alike).
    Invalid UTF-8 never gets here: protobuf refuses it when parsing a string field."""
    if "\x00" in value:
        raise ValidationError(field, f"contains a NUL character (U+0000) at index {value.index(chr(0))}")
    return value


def check_description(value: str, field: str) -> str:
    if len(value) > MAX_DESCRIPTION_CHARS:
        raise ValidationError(field, f"longer than {MAX_DESCRIPTION_CHARS} characters")
    return check_text(value, field)


def _finite(value: float, field: str) -> float:
    if not math.isfinite(value):
        raise ValidationError(field, f"must be finite, got {value}")
    return float(value)


def _vector(msg, field: str) -> tuple[float, float, float]:
    return (_finite(msg.x, f"{field}.x"), _finite(msg.y, f"{field}.y"), _finite(msg.z, f"{field}.z"))


def _quaternion(msg, field: str) -> tuple[float, float, float, float]:
    q = tuple(_finite(getattr(msg, c), f"{field}.{c}") for c in "wxyz")
    norm = math.sqrt(sum(c * c for c in q))
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        raise ValidationError(field, f"quaternion must have unit norm, got |q| = {norm:.9g}")
    return q


def transform_matrix(msg, field: str, limits: IngestSettings) -> np.ndarray:
    """A validated 4x4 float64 rigid transform from a common.Transform."""
    which = msg.WhichOneof("representation")
    if which is None:
        raise ValidationError(field, "required: give matrix or translation_rotation")
    if which == "translation_rotation":
        tr = msg.translation_rotation
        if not tr.HasField("rotation"):
            raise ValidationError(f"{field}.translation_rotation.rotation", "required")
        t = _vector(tr.translation, f"{field}.translation_rotation.translation")
        return matrix_from_tq(t, _quaternion(tr.rotation, f"{field}.translation_rotation.rotation"))
    values = list(msg.matrix.m)
    mfield = f"{field}.matrix.m"
    if len(values) != 16:
        raise ValidationError(mfield, f"needs 16 values (row-major 4x4), got {len(values)}")
    T = np.array(values, dtype=np.float64).reshape(4, 4)
    if not np.isfinite(T).all():
        raise ValidationError(mfield, "all 16 values must be finite")
    if not np.allclose(T[3], (0, 0, 0, 1), atol=1e-9):
        raise ValidationError(mfield, f"last row must be 0 0 0 1, got {T[3].tolist()}")
    error = rotation_error(T[:3, :3])
    if error > limits.rotation_tolerance:
        raise ValidationError(mfield, f"rotation block is not a proper rotation (orthonormal, det +1): "
                                      f"error {error:.3g} > tolerance {limits.rotation_tolerance:g}")
    return T


def point_bytes(msg, field: str, max_points: int, *, required: bool) -> tuple[int, bytes, bytes | None]:
    """(count, xyzi bytes, labels bytes or None) of a validated common.PointCloud."""
    count = msg.point_count
    xyzi = msg.xyzi  # each attribute access copies the bytes: read it once
    if count == 0:
        if required or xyzi:
            raise ValidationError(f"{field}.point_count", "must be > 0 (the scan is empty)")
        return 0, b"", None
    if count > max_points:
        raise ValidationError(f"{field}.point_count", f"{count} points exceed the limit of {max_points}", too_large=True)
    _check_int32(count, f"{field}.point_count")  # the n_points columns, whatever max_points is configured to
    if len(xyzi) != 16 * count:
        raise ValidationError(f"{field}.xyzi", f"holds {len(xyzi)} bytes; {count} points need {16 * count} "
                                               "(little-endian float32 x, y, z, intensity)")
    points = np.frombuffer(xyzi, dtype="<f4").reshape(count, 4)
    if not math.isfinite(points.sum(dtype=np.float64)):  # fast path; a NaN or inf anywhere poisons the sum
        bad = int((~np.isfinite(points).all(axis=1)).sum())
        if bad == count:
            raise ValidationError(f"{field}.xyzi", "every point is NaN or infinite")
        raise ValidationError(f"{field}.xyzi", f"{bad} of {count} points have non-finite values; drop them before sending")
    labels = msg.labels or None
    if labels is not None and len(labels) != 4 * count:
        raise ValidationError(f"{field}.labels", f"holds {len(labels)} bytes; {count} points need {4 * count}")
    return count, xyzi, labels


def _box(msg, field: str) -> Box3:
    center = _vector(msg.center, f"{field}.center")
    size = _vector(msg.size, f"{field}.size")
    if min(size) <= 0:
        raise ValidationError(f"{field}.size", f"side lengths must be > 0, got {size}")
    q = _quaternion(msg.orientation, f"{field}.orientation") if msg.HasField("orientation") else (1.0, 0.0, 0.0, 0.0)
    return Box3(center, size, q)


def _label(value: str, field: str, limits: IngestSettings) -> str:
    text = value.strip()
    if not text:
        raise ValidationError(field, "must not be empty")
    if len(text) > limits.max_label_chars:
        raise ValidationError(field, f"longer than {limits.max_label_chars} characters")
    return check_text(text, field)


def _camera_id(value: str, field: str, limits: IngestSettings) -> str:
    if len(value) > limits.max_label_chars:  # part of a track's key: as short as a label
        raise ValidationError(field, f"longer than {limits.max_label_chars} characters")
    return check_text(value, field)


def _score(value: float, field: str) -> float:
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise ValidationError(field, f"must be in [0, 1], got {value}")
    return float(value)


def keyframe_record(msg, limits: IngestSettings, now: float) -> KeyframeRecord:
    agent_id = check_agent_id(msg.agent_id, "keyframe.agent_id")
    seq = _check_int64(msg.seq, "keyframe.seq")
    stamp = _finite(msg.stamp, "keyframe.stamp")
    if not (now - limits.max_past_s <= stamp <= now + limits.max_future_s):
        raise ValidationError("keyframe.stamp", f"{stamp:.3f} is outside the accepted window "
                              f"[now - {limits.max_past_s:g} s, now + {limits.max_future_s:g} s] (server time {now:.3f})",
                              out_of_range=True)
    if not msg.HasField("T_odom_keyframe"):
        raise ValidationError("keyframe.T_odom_keyframe", "required")
    T = transform_matrix(msg.T_odom_keyframe, "keyframe.T_odom_keyframe", limits)
    if not msg.HasField("scan"):
        raise ValidationError("keyframe.scan", "required")
    count, xyzi, labels = point_bytes(msg.scan, "keyframe.scan", limits.max_points, required=True)
    digest = hashlib.sha256()
    for part in (agent_id.encode(), struct.pack("<Qd", seq, stamp), T.astype("<f8").tobytes(), xyzi, labels or b""):
        digest.update(part)
    return KeyframeRecord(agent_id, seq, stamp, T, count, xyzi, labels, digest.hexdigest())


def _static(msg, field: str, limits: IngestSettings) -> StaticObservationRecord:
    label = _label(msg.label, f"{field}.label", limits)
    score = _score(msg.score, f"{field}.score")
    box = _box(msg.box, f"{field}.box") if msg.HasField("box") else None
    count, xyzi, _ = point_bytes(msg.points, f"{field}.points", limits.max_object_points, required=False)
    if box is None and count == 0:
        raise ValidationError(f"{field}.box", "required when no points are given")
    position = box.center if box else tuple(float(v) for v in np.frombuffer(xyzi, "<f4").reshape(-1, 4)[:, :3].mean(0))
    camera_id = _camera_id(msg.camera_id, f"{field}.camera_id", limits)
    return StaticObservationRecord(label, score, position, box, count, xyzi or None, camera_id)


def _dynamic(msg, field: str, limits: IngestSettings) -> DynamicObservationRecord:
    if not msg.HasField("centroid"):
        raise ValidationError(f"{field}.centroid", "required")
    stamp = _finite(msg.stamp, f"{field}.stamp")
    return DynamicObservationRecord(
        _check_int64(msg.track_instance_id, f"{field}.track_instance_id"),
        _camera_id(msg.camera_id, f"{field}.camera_id", limits),
        _label(msg.label, f"{field}.label", limits), _score(msg.score, f"{field}.score"),
        _vector(msg.centroid, f"{field}.centroid"),
        _box(msg.box, f"{field}.box") if msg.HasField("box") else None, stamp if stamp > 0 else None)


def observation_batch_record(msg, limits: IngestSettings) -> ObservationBatchRecord:
    agent_id = check_agent_id(msg.agent_id, "observations.agent_id")
    keyframe_seq = _check_int64(msg.keyframe_seq, "observations.keyframe_seq")
    batch = _check_int32(msg.batch, "observations.batch")
    total = len(msg.static_objects) + len(msg.dynamic_objects)
    if total > limits.max_observations:
        raise ValidationError("observations", f"{total} observations exceed the limit of {limits.max_observations}",
                              too_large=True)
    _check_int32(total, "observations")  # the n_static, n_dynamic and idx columns, whatever the limit is
    static = tuple(_static(o, f"observations.static_objects[{i}]", limits) for i, o in enumerate(msg.static_objects))
    dynamic = tuple(_dynamic(o, f"observations.dynamic_objects[{i}]", limits)
                    for i, o in enumerate(msg.dynamic_objects))
    digest = hashlib.sha256(msg.SerializeToString(deterministic=True)).hexdigest()
    return ObservationBatchRecord(agent_id, keyframe_seq, batch, static, dynamic, digest)
