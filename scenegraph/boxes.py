"""Oriented boxes in the world: yaw about the world up axis (z), exact overlap volume and IoU.

A box observed in a keyframe frame is moved into the world through ``T_world_keyframe``; its heading
is the world-ground-plane direction of its rotated x axis. Pitch and roll of the result are dropped
(static objects stand on a near-level ground), so a world box is a yaw-rotated rectangle in x-y
times a z interval. Overlap volume = area of the intersection of the two rectangles (convex polygon
clipping, Sutherland-Hodgman) x the overlap of the z intervals: exact for such boxes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from urbansg.core.records import Box3
from urbansg.core.geometry import yaw_quaternion


@dataclass(frozen=True)
class GroundBox:
    """World box: centre, size = (length along yaw, width, height), yaw about world z (radians)."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float

    @property
    def volume(self) -> float:
        return self.size[0] * self.size[1] * self.size[2]

    def footprint(self) -> np.ndarray:
        """(4, 2) corners in counter-clockwise order."""
        return np.array(self.corners)

    @cached_property
    def corners(self) -> tuple[tuple[float, float], ...]:
        """Counter-clockwise footprint corners as plain floats (the overlap test runs on these)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hl, hw = self.size[0] / 2, self.size[1] / 2
        x, y = self.center[0], self.center[1]
        return tuple((x + c * u - s * v, y + s * u + c * v) for u, v in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)))

    def z_range(self) -> tuple[float, float]:
        return self.center[2] - self.size[2] / 2, self.center[2] + self.size[2] / 2

    def xy_radius(self) -> float:
        return self._xy_radius

    @cached_property
    def _xy_radius(self) -> float:
        return math.hypot(self.size[0], self.size[1]) / 2

    def to_box3(self) -> Box3:
        return Box3(self.center, self.size, yaw_quaternion(self.yaw))


def box_in_world(box: Box3, T_world_keyframe: np.ndarray, min_extent: float = 0.0) -> GroundBox:
    # plain floats: numpy's per-call overhead dominates 3x3 products, and this runs once per moved observation
    (r00, r01, r02, tx), (r10, r11, r12, ty), (r20, r21, r22, tz) = T_world_keyframe[:3].tolist()
    w, x, y, z = (float(v) for v in box.quat_wxyz)
    n2 = w * w + x * x + y * y + z * z
    if not n2 > 0:
        raise ValueError(f"box quaternion {box.quat_wxyz!r} has no length")
    # the box's x axis in the keyframe frame (first column of its rotation matrix), then in the world
    ax, ay, az = (1 - 2 * (y * y + z * z) / n2), 2 * (x * y + w * z) / n2, 2 * (x * z - w * y) / n2
    hx, hy = r00 * ax + r01 * ay + r02 * az, r10 * ax + r11 * ay + r12 * az
    cx, cy, cz = (float(v) for v in box.center)
    center = (r00 * cx + r01 * cy + r02 * cz + tx, r10 * cx + r11 * cy + r12 * cz + ty, r20 * cx + r21 * cy + r22 * cz + tz)
    size = tuple(max(float(v), min_extent) for v in box.size)
    return GroundBox(center, size, math.atan2(hy, hx))


def polygon_area(poly) -> float:
    """Signed area (positive counter-clockwise) of a sequence of (x, y) vertices."""
    n = len(poly)
    if n < 3:
        return 0.0
    return 0.5 * sum(poly[i][0] * poly[(i + 1) % n][1] - poly[(i + 1) % n][0] * poly[i][1] for i in range(n))


def clip_convex(subject, clip) -> list[tuple[float, float]]:
    """Intersection of two convex counter-clockwise polygons (Sutherland-Hodgman), as a vertex list."""
    out = [(float(p[0]), float(p[1])) for p in subject]
    for i in range(len(clip)):
        if not out:
            break
        ax, ay = clip[i]
        bx, by = clip[(i + 1) % len(clip)]
        ex, ey = bx - ax, by - ay
        inp, out = out, []
        side = [ex * (py - ay) - ey * (px - ax) for px, py in inp]  # >= 0: left of the edge = inside
        for k in range(len(inp)):
            p, q = inp[k], inp[(k + 1) % len(inp)]
            sp, sq = side[k], side[(k + 1) % len(inp)]
            if sp >= 0:
                out.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def overlap_volume(a: GroundBox, b: GroundBox) -> float:
    """Exact intersection volume of two yaw-rotated boxes."""
    (a0, a1), (b0, b1) = a.z_range(), b.z_range()
    dz = min(a1, b1) - max(a0, b0)
    if dz <= 0:
        return 0.0
    if math.dist(a.center[:2], b.center[:2]) > a.xy_radius() + b.xy_radius():
        return 0.0
    return max(polygon_area(clip_convex(a.corners, b.corners)), 0.0) * dz


def footprint_gap(a: GroundBox, b: GroundBox) -> float:
    """Ground-plane distance between two footprints (0 when they touch or overlap; inf when the z intervals
    are apart): the nearest vertex of one to an edge of the other, both ways (exact for convex polygons)."""
    (a0, a1), (b0, b1) = a.z_range(), b.z_range()
    if min(a1, b1) < max(a0, b0):
        return math.inf
    if polygon_area(clip_convex(a.corners, b.corners)) > 0 or _inside(a.corners[0], b.corners) \
            or _inside(b.corners[0], a.corners):
        return 0.0
    return min(min(_segment_distance(p, q[i], q[(i + 1) % 4]) for p in r for i in range(4))
               for r, q in ((a.corners, b.corners), (b.corners, a.corners)))


def _inside(p, poly) -> bool:
    """``p`` inside or on a convex counter-clockwise polygon."""
    return all((poly[(i + 1) % len(poly)][0] - poly[i][0]) * (p[1] - poly[i][1])
               - (poly[(i + 1) % len(poly)][1] - poly[i][1]) * (p[0] - poly[i][0]) >= 0 for i in range(len(poly)))


def _segment_distance(p, a, b) -> float:
    ex, ey = b[0] - a[0], b[1] - a[1]
    n2 = ex * ex + ey * ey
    t = 0.0 if n2 == 0 else min(1.0, max(0.0, ((p[0] - a[0]) * ex + (p[1] - a[1]) * ey) / n2))
    return math.hypot(p[0] - a[0] - t * ex, p[1] - a[1] - t * ey)


def overlap_ratio(a: GroundBox, b: GroundBox) -> float:
    """Overlap volume / volume of the smaller box (CURB-OSG's association measure)."""
    smaller = min(a.volume, b.volume)
    return overlap_volume(a, b) / smaller if smaller > 0 else 0.0


def iou(a: GroundBox, b: GroundBox) -> float:
    inter = overlap_volume(a, b)
    union = a.volume + b.volume - inter
    return inter / union if union > 0 else 0.0


def fuse_boxes(boxes: list[GroundBox]) -> GroundBox:
    """Robust fusion, independent of the order given: component-wise median centre and size, and the
    doubled-angle circular mean yaw (a box looks the same turned by 180 degrees). A member whose yaw
    is nearer 90 degrees off is turned by 90 degrees first (length and width swapped)."""
    key = sorted(boxes, key=lambda g: (g.center, g.size, g.yaw))  # same float sums for any input order
    doubled = sum(complex(math.cos(2 * g.yaw), math.sin(2 * g.yaw)) for g in key)
    yaw = 0.5 * math.atan2(doubled.imag, doubled.real) if abs(doubled) > 1e-9 else key[0].yaw
    sizes = []
    for g in key:
        off = (g.yaw - yaw + math.pi / 2) % math.pi - math.pi / 2  # in [-90, 90) degrees
        swapped = abs(off) > math.pi / 4
        sizes.append((g.size[1], g.size[0], g.size[2]) if swapped else g.size)
    center = tuple(_median([g.center[i] for g in key]) for i in range(3))
    size = tuple(_median([v[i] for v in sizes]) for i in range(3))
    return GroundBox(center, size, yaw)


def _median(values: list[float]) -> float:
    """np.median's value (mean of the two middle ones for an even count) without numpy's per-call cost."""
    v = sorted(values)
    mid = len(v) // 2
    return float(v[mid]) if len(v) % 2 else float((v[mid - 1] + v[mid]) / 2)


def box_from_world_points(points: np.ndarray, min_extent: float = 0.0, trim: float = 0.0,
                          yaw: float | None = None) -> GroundBox:
    """Yaw box around world points: heading ``yaw`` (default: that of the minimum-area rectangle of the x-y
    points, exact, rotating calipers over the convex hull), extents = the points' range along each box axis and
    z (``trim``: that share of the points ignored at each end of each axis). Points are sorted first: the same
    box for any order."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    xyz = xyz[np.lexsort((xyz[:, 2], xyz[:, 1], xyz[:, 0]))]
    if yaw is None:
        yaw = _min_area_yaw(xyz[:, :2])
    c, s = math.cos(yaw), math.sin(yaw)
    u = xyz[:, 0] * c + xyz[:, 1] * s
    v = -xyz[:, 0] * s + xyz[:, 1] * c
    lo, hi = (trim, 1.0 - trim) if trim > 0 else (0.0, 1.0)
    (u0, u1), (v0, v1), (z0, z1) = (np.quantile(a, [lo, hi]) for a in (u, v, xyz[:, 2]))
    cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
    center = (float(cu * c - cv * s), float(cu * s + cv * c), float((z0 + z1) / 2))
    size = tuple(float(max(d, min_extent)) for d in (u1 - u0, v1 - v0, z1 - z0))
    return GroundBox(center, size, float(yaw))


def _min_area_yaw(xy: np.ndarray) -> float:
    """Heading in [0, pi/2) of the minimum-area enclosing rectangle (one side lies on a hull edge)."""
    if len(xy) < 3:
        return 0.0
    try:
        from scipy.spatial import ConvexHull

        hull = xy[ConvexHull(xy).vertices]
    except Exception:  # collinear or repeated points: no 2-D hull
        return 0.0
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.unique(np.round(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), math.pi / 2), 12))
    best, best_area = 0.0, math.inf
    for a in angles:
        c, s = math.cos(a), math.sin(a)
        u, v = hull[:, 0] * c + hull[:, 1] * s, -hull[:, 0] * s + hull[:, 1] * c
        area = (u.max() - u.min()) * (v.max() - v.min())
        if area < best_area - 1e-12:
            best, best_area = float(a), area
    return best


def rectangle_heading(boxes: list[GroundBox]) -> float:
    """Mean heading of rectangles modulo 90 degrees (quadrupled-angle circular mean, in [-pi/4, pi/4)): a box
    turned by 90 degrees is the same box with length and width swapped, which a box fitted to points does not care
    about. Sorted first: the same float sums for any order."""
    angles = sorted((4 * g.yaw) % (2 * math.pi) for g in boxes)
    c, s = math.fsum(math.cos(a) for a in angles), math.fsum(math.sin(a) for a in angles)
    return 0.25 * math.atan2(s, c) if math.hypot(c, s) > 1e-9 else 0.0
