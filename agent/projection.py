"""2-D detections -> 3-D object observations from the LiDAR points that fall inside them.

Per detection: points projecting into the mask (or the box when there is no mask) are candidates;
those too far in front of or behind the median range are dropped (REFERENCE "static point
outliers"), then the largest cluster of what remains is kept (density step: removes stray points
of the background that survive the range gate). For box-only detections the median is taken over
the central ``box_core_fraction`` of the box, where the object itself dominates. Static objects
must also look like objects (``plausible_static``): a false box on a wall or the road is dropped.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from urbansg.core.agent_config import ProjectionConfig
from agent.vocabulary import Role, kind_of, role_of
from urbansg.sources.base import CameraFrame, Detection2D

MIN_BOX_SIDE_M = 0.05  # the wire requires sizes > 0; a pole's points can be collinear in x-y


@dataclass(frozen=True)
class CameraProjection:
    """Points of one cloud seen by one camera (computed once per camera and frame)."""

    camera_id: str
    index: np.ndarray  # (K,) indices into the cloud of the points in front of the camera and inside the image
    pixel: np.ndarray  # (K,2) int pixel column, row; sorted by row, so a detection looks at its rows only
    range_m: np.ndarray  # (K,) distance to the camera centre


@dataclass(frozen=True)
class ObjectObservation:
    label: str
    kind: str | None
    role: Role
    score: float
    camera_id: str
    point_index: np.ndarray  # (K,) indices into the projected cloud
    points: np.ndarray  # (K,3) float32 in the cloud's (LiDAR / keyframe) frame
    center: tuple[float, float, float]  # oriented box (yaw about z)
    size: tuple[float, float, float]  # length along yaw, width, height
    yaw: float
    aabb_min: tuple[float, float, float]
    aabb_max: tuple[float, float, float]
    median_range_m: float
    n_candidates: int  # points inside the mask/box before outlier rejection
    track_id: int | None = None

    @property
    def centroid(self) -> np.ndarray:
        return self.points.mean(axis=0).astype(np.float64)


def camera_coordinates(xyz: np.ndarray, camera: CameraFrame) -> np.ndarray:
    """(N,3) float32 points in the camera frame. Contiguous float32 keeps the product on BLAS (a
    strided (N,4)[:, :3] view falls back to numpy's slow loop, ~25x slower on 120k points)."""
    T_camera_lidar = np.linalg.inv(camera.T_lidar_camera)
    xyz3 = np.ascontiguousarray(np.asarray(xyz)[:, :3], dtype=np.float32)
    return xyz3 @ T_camera_lidar[:3, :3].T.astype(np.float32) + T_camera_lidar[:3, 3].astype(np.float32)


def project_cloud(xyz: np.ndarray, camera: CameraFrame, min_depth: float = 1.0) -> CameraProjection:
    """Only points in front of the camera are transformed fully: the depth row alone is a third of the
    product, and a camera of a surround rig sees about a quarter of the scan."""
    T_camera_lidar = np.linalg.inv(camera.T_lidar_camera)
    xyz3 = np.ascontiguousarray(np.asarray(xyz)[:, :3], dtype=np.float32)
    depth = xyz3 @ T_camera_lidar[2, :3].astype(np.float32) + np.float32(T_camera_lidar[2, 3])
    front = np.flatnonzero(depth > min_depth)
    pf = xyz3[front] @ T_camera_lidar[:3, :3].T.astype(np.float32) + T_camera_lidar[:3, 3].astype(np.float32)
    k = camera.intrinsics
    inv_z = 1.0 / pf[:, 2]
    u = np.floor(pf[:, 0] * inv_z * k.fx + k.cx).astype(np.int64)
    v = np.floor(pf[:, 1] * inv_z * k.fy + k.cy).astype(np.int64)
    inside = np.flatnonzero((u >= 0) & (u < k.width) & (v >= 0) & (v < k.height))
    inside = inside[np.argsort(v[inside], kind="stable")]
    pin = pf[inside]
    return CameraProjection(camera.camera_id, front[inside], np.column_stack([u[inside], v[inside]]),
                            np.sqrt(np.einsum("ij,ij->i", pin, pin)))


def _row_span(projection: CameraProjection, detection: Detection2D) -> slice:
    """The projected points on the image rows the detection's mask (or box) covers: a superset the
    exact test then narrows (the points are sorted by row)."""
    if detection.mask is not None:
        rows = np.flatnonzero(detection.mask.any(axis=1))
        if len(rows) == 0:
            return slice(0, 0)
        r0, r1 = int(rows[0]), int(rows[-1]) + 1
    else:
        r0, r1 = int(np.floor(detection.box_xyxy[1])) - 1, int(np.ceil(detection.box_xyxy[3])) + 1
    lo, hi = np.searchsorted(projection.pixel[:, 1], [r0, r1], side="left")
    return slice(int(lo), int(hi))


def _in_box(pixel: np.ndarray, box, fraction: float = 1.0) -> np.ndarray:
    x0, y0, x1, y1 = box
    cx, cy, hw, hh = (x0 + x1) / 2, (y0 + y1) / 2, fraction * (x1 - x0) / 2, fraction * (y1 - y0) / 2
    return (np.abs(pixel[:, 0] + 0.5 - cx) <= hw) & (np.abs(pixel[:, 1] + 0.5 - cy) <= hh)


def largest_cluster(xyz: np.ndarray, radius: float) -> np.ndarray:
    """Boolean mask of the points in the largest cluster; clustering runs on cells of radius/2
    (neighbouring cells linked), so its cost grows with the occupied volume, not the point count."""
    cell = np.floor(xyz / (radius / 2)).astype(np.int64)
    cell -= cell.min(axis=0)
    key = (cell[:, 0] << 42) | (cell[:, 1] << 21) | cell[:, 2]  # one int per cell: 1-D unique is much faster
    _, first, cell_of = np.unique(key, return_index=True, return_inverse=True)
    cells = cell[first]
    if len(cells) == 1:
        return np.ones(len(xyz), bool)
    pairs = cKDTree(cells.astype(np.float64)).query_pairs(np.sqrt(3) * 1.01, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(cells), len(cells)))
    component = connected_components(graph, directed=False)[1]
    point_component = component[cell_of]
    return point_component == np.bincount(point_component).argmax()


def oriented_box(xyz: np.ndarray) -> tuple[tuple, tuple, float]:
    """(center, size, yaw) of the minimum-area x-y rectangle extruded over the z extent."""
    (cx, cy), (w, h), angle_deg = cv2.minAreaRect(xyz[:, :2].astype(np.float32))
    z0, z1 = float(xyz[:, 2].min()), float(xyz[:, 2].max())
    size = (max(float(w), MIN_BOX_SIDE_M), max(float(h), MIN_BOX_SIDE_M), max(z1 - z0, MIN_BOX_SIDE_M))
    return (float(cx), float(cy), (z0 + z1) / 2), size, float(np.radians(angle_deg))


def plausible_static(size: tuple[float, float, float], config: ProjectionConfig) -> bool:
    """Rejects what a wrong box lands on: flat ground patches and planar walls (poles and signs are
    thin, but in at most one dimension wide)."""
    thin, middle, _ = sorted(size)
    return size[2] >= config.min_static_height_m and not (thin < config.planar_thickness_m
                                                          and middle > config.planar_extent_m)


def observe(detection: Detection2D, projection: CameraProjection, xyz: np.ndarray,
            config: ProjectionConfig = ProjectionConfig()) -> ObjectObservation | None:
    """The 3-D observation of one detection, or None when too few points survive."""
    span = _row_span(projection, detection)
    px, ranges, index = projection.pixel[span], projection.range_m[span], projection.index[span]
    if detection.mask is not None:
        inside = detection.mask[px[:, 1], px[:, 0]]
        core = inside
    else:
        inside = _in_box(px, detection.box_xyxy)
        core = _in_box(px, detection.box_xyxy, config.box_core_fraction)
    if core.sum() < config.min_points:
        return None
    median = float(np.median(ranges[core]))
    base = config.range_margin_by_kind_m.get(kind_of(detection.label) or "", config.range_margin_m)
    margin = max(base, config.range_margin_rel * median)
    keep = np.flatnonzero(inside & (np.abs(ranges - median) <= margin))
    if len(keep) < config.min_points:
        return None
    points = np.asarray(xyz[index[keep], :3], dtype=np.float32)
    dense = largest_cluster(points.astype(np.float64), config.cluster_radius_m)
    keep, points = keep[dense], points[dense]
    if len(keep) < config.min_points:
        return None
    center, size, yaw = oriented_box(points)
    if role_of(detection.label) is Role.STATIC and not plausible_static(size, config):
        return None
    return ObjectObservation(detection.label, kind_of(detection.label), role_of(detection.label), float(detection.score),
                             projection.camera_id, index[keep], points, center, size, yaw,
                             tuple(float(v) for v in points.min(axis=0)), tuple(float(v) for v in points.max(axis=0)),
                             float(np.median(ranges[keep])), int(inside.sum()), detection.track_id)


def transformed(observation: ObjectObservation, T_target_source: np.ndarray) -> ObjectObservation:
    """The observation in another frame (boxes refitted to the moved points)."""
    points = (observation.points.astype(np.float64) @ T_target_source[:3, :3].T + T_target_source[:3, 3])
    center, size, yaw = oriented_box(points)
    return replace(observation, points=points.astype(np.float32), center=center, size=size, yaw=yaw,
                   aabb_min=tuple(float(v) for v in points.min(axis=0)),
                   aabb_max=tuple(float(v) for v in points.max(axis=0)))
