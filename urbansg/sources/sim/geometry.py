"""Small geometry helpers: a labelled triangle-mesh builder, polylines (poses: urbansg.core.geometry)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray  # (V,3) float32, world frame
    triangles: np.ndarray  # (T,3) int32
    semantic: np.ndarray  # (T,) int32 SemanticKITTI class of each triangle
    instance: np.ndarray  # (T,) int32 object id of each triangle, 0 = stuff


class MeshBuilder:
    """Accumulates triangles, each tagged with a class and an instance, into one mesh."""

    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._sem: list[np.ndarray] = []
        self._inst: list[np.ndarray] = []
        self._n = 0

    def add(self, vertices: np.ndarray, triangles: np.ndarray, semantic: int, instance: int = 0) -> None:
        vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        if len(triangles) == 0:
            return
        self._v.append(vertices)
        self._t.append(triangles + self._n)
        self._sem.append(np.full(len(triangles), semantic, np.int32))
        self._inst.append(np.full(len(triangles), instance, np.int32))
        self._n += len(vertices)

    def add_box(self, center, size, yaw: float, semantic: int, instance: int = 0) -> None:
        """An oriented box; center is the box centre, size (length along yaw, width, height)."""
        self.add(*box_mesh(center, size, yaw), semantic, instance)

    def build(self) -> Mesh:
        if not self._t:
            return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros(0, np.int32), np.zeros(0, np.int32))
        return Mesh(
            np.concatenate(self._v).astype(np.float32),
            np.concatenate(self._t).astype(np.int32),
            np.concatenate(self._sem),
            np.concatenate(self._inst),
        )


_BOX_TRIS = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]]
)


def box_corners(center, size, yaw: float) -> np.ndarray:
    """(8,3) corners: bottom face 0-3 counter-clockwise, top face 4-7 above them."""
    length, width, height = size
    x = np.array([1, -1, -1, 1]) * length / 2
    y = np.array([1, 1, -1, -1]) * width / 2
    c, s = np.cos(yaw), np.sin(yaw)
    xy = np.stack([c * x - s * y, s * x + c * y], 1)
    bottom = np.column_stack([xy, np.full(4, -height / 2)])
    top = np.column_stack([xy, np.full(4, height / 2)])
    return np.vstack([bottom, top]) + np.asarray(center, dtype=np.float64)


def box_mesh(center, size, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    return box_corners(center, size, yaw), _BOX_TRIS


def prism_mesh(center_xy, radius: float, z0: float, z1: float, sides: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A vertical n-gon prism (trunks, poles): cheap stand-in for a cylinder."""
    a = np.arange(sides) * 2 * np.pi / sides
    ring = np.column_stack([np.cos(a) * radius + center_xy[0], np.sin(a) * radius + center_xy[1]])
    v = np.vstack([np.column_stack([ring, np.full(sides, z0)]), np.column_stack([ring, np.full(sides, z1)])])
    tris = []
    for i in range(sides):
        j = (i + 1) % sides
        tris += [[i, j, sides + j], [i, sides + j, sides + i]]
    for i in range(1, sides - 1):
        tris += [[0, i + 1, i], [sides, sides + i, sides + i + 1]]
    return v, np.array(tris)


def octahedron_mesh(center, radii) -> tuple[np.ndarray, np.ndarray]:
    """A low-poly ellipsoid (tree crowns): octahedron scaled by per-axis radii."""
    rx, ry, rz = radii
    v = np.array([[rx, 0, 0], [-rx, 0, 0], [0, ry, 0], [0, -ry, 0], [0, 0, rz], [0, 0, -rz]]) + center
    t = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    return v, t


def polygon_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def triangulate_polygon(xy: np.ndarray) -> np.ndarray:
    """Ear clipping for a simple polygon (building roofs); returns (T,3) indices, may be empty."""
    n = len(xy)
    idx = list(range(n)) if polygon_area(xy) > 0 else list(range(n))[::-1]
    tris: list[list[int]] = []
    guard = 0
    while len(idx) > 3 and guard < 4 * n * n:
        guard += 1
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = xy[i0], xy[i1], xy[i2]
            if _cross(b - a, c - b) <= 1e-12:
                continue
            others = [xy[j] for j in idx if j not in (i0, i1, i2)]
            if any(_in_triangle(p, a, b, c) for p in others):
                continue
            tris.append([i0, i1, i2])
            idx.pop(k)
            break
        else:
            return np.array(tris, dtype=np.int64).reshape(-1, 3)  # degenerate polygon: keep what we have
    if len(idx) == 3:
        tris.append(idx)
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def _cross(u, v) -> float:
    return float(u[0] * v[1] - u[1] * v[0])


def _in_triangle(p, a, b, c) -> bool:
    d1, d2, d3 = _cross(b - a, p - a), _cross(c - b, p - b), _cross(a - c, p - c)
    return d1 >= 0 and d2 >= 0 and d3 >= 0


def extrude_polygon(xy: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Walls and flat roof of a footprint (closing vertex removed by the caller)."""
    n = len(xy)
    v = np.vstack([np.column_stack([xy, np.zeros(n)]), np.column_stack([xy, np.full(n, height)])])
    tris = []
    for i in range(n):
        j = (i + 1) % n
        tris += [[i, j, n + j], [i, n + j, n + i]]
    roof = triangulate_polygon(xy) + n
    return v, np.vstack([np.array(tris), roof]) if len(roof) else np.array(tris)


class Polyline:
    """A 2-D path parametrised by arc length."""

    def __init__(self, xy: np.ndarray) -> None:
        xy = np.asarray(xy, dtype=np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
        self.xy = xy[keep]
        seg = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s) -> np.ndarray:
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        return np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], -1)

    def heading(self, s, window: float = 2.5) -> np.ndarray:
        """Yaw of the chord over +-window metres: smooth through corners, like a car turning."""
        s = np.asarray(s, dtype=np.float64)
        d = self.at(s + window) - self.at(s - window)
        return np.arctan2(d[..., 1], d[..., 0])

    def offset(self, d: float) -> "Polyline":
        """Parallel path shifted d metres to the left (negative: right)."""
        return Polyline(offset_polyline(self.xy, d))


def offset_polyline(xy: np.ndarray, d: float) -> np.ndarray:
    if len(xy) < 2:
        return xy.copy()
    t = np.diff(xy, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    seg_normals = np.column_stack([-t[:, 1], t[:, 0]])
    normals = np.vstack([seg_normals[:1], seg_normals[:-1] + seg_normals[1:], seg_normals[-1:]])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
    return xy + d * normals
