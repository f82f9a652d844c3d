"""Pinhole cameras around the vehicle; per-pixel instance and class masks by ray casting (no images).

Two renderers of the same masks:
- ``MaskRenderer.render_raycast``: one ray through every pixel centre (the reference; what the simulator did
  before and ``bench/bench_sim.py`` compares with);
- ``MaskRenderer.render`` (default): a coarse ray every ``stride`` pixels, then one ray per pixel only where the
  picture can differ from the coarse one: in blocks whose coarse neighbourhood is not of one label (edges of
  buildings, roads, sky) and in blocks covered by the projected 3-D box of any object other than a building
  (poles, signs, lights, trees, parked cars and the moving actors: thin or small things the coarse grid could
  step over). Those pixels get exactly the reference's answer; the rest take their block's label. Depth in a
  filled block is the coarse sample's (an approximation; nothing downstream reads it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from urbansg.sources.base import CameraIntrinsics
from urbansg.sources.sim.raycast import WorldCaster, rotate
from urbansg.core.geometry import pose_from_xy_yaw

# camera axes (x right, y down, z forward) expressed in the vehicle frame (x forward, y left, z up)
R_VEHICLE_CAMERA_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraModel:
    camera_id: str
    intrinsics: CameraIntrinsics
    T_vehicle_camera: np.ndarray
    max_range: float = 150.0

    def ray_directions(self) -> np.ndarray:
        """(H*W,3) unit rays through pixel centres, camera frame, row-major."""
        k = self.intrinsics
        u, v = np.meshgrid(np.arange(k.width) + 0.5, np.arange(k.height) + 0.5)
        d = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1).reshape(-1, 3)
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def pinhole(width: int, height: int, hfov_deg: float) -> CameraIntrinsics:
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return CameraIntrinsics(fx=f, fy=f, cx=width / 2, cy=height / 2, width=width, height=height)


def surround_rig(width: int = 640, height: int = 360, hfov_deg: float = 90.0, mount_height: float = 1.6,
                 n_cameras: int = 4) -> tuple[CameraModel, ...]:
    """Cameras evenly spaced in yaw (front first), 90 degrees each by default: full surround."""
    names = {0: "front", 90: "left", 180: "rear", 270: "right"}
    out = []
    for i in range(n_cameras):
        yaw_deg = round(i * 360 / n_cameras)
        yaw = np.radians(yaw_deg)
        Rz = pose_from_xy_yaw(0.0, 0.0, yaw)[:3, :3]
        T = np.eye(4)
        T[:3, :3] = Rz @ R_VEHICLE_CAMERA_FORWARD
        T[:3, 3] = Rz @ np.array([1.0, 0.0, 0.0]) + [0.0, 0.0, mount_height]
        out.append(CameraModel(names.get(yaw_deg, f"cam{yaw_deg:03d}"), pinhole(width, height, hfov_deg), T))
    return tuple(out)


@dataclass(frozen=True)
class Masks:
    instance: np.ndarray  # (H,W) int32, 0 = no object (road, ground, sky)
    semantic: np.ndarray  # (H,W) int32 SemanticKITTI class, 0 = sky / beyond range
    depth: np.ndarray  # (H,W) float32 metres along the ray, inf = nothing


# box edges (corner index pairs of sim.geometry.box_corners)
_BOX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


def projected_rects(corners_world: np.ndarray, T_camera_world: np.ndarray, K: np.ndarray, width: int, height: int,
                    near: float = 0.05, max_range: float = 150.0) -> tuple[np.ndarray, np.ndarray]:
    """Image rectangles (x0, y0, x1, y1, pixels, clipped to the image) that contain the projection of each box
    (N,8,3 world corners): the box is clipped against the near plane first, so a box beside or around the
    camera still gets a (large) conservative rectangle. Returns (rects (N,4) int, visible (N,) bool)."""
    n = len(corners_world)
    if not n:
        return np.zeros((0, 4), int), np.zeros(0, bool)
    pc = np.einsum("nkj,ij->nki", corners_world, T_camera_world[:3, :3]) + T_camera_world[:3, 3]  # (N,8,3)
    p0, p1 = pc[:, _BOX_EDGES[:, 0]], pc[:, _BOX_EDGES[:, 1]]  # (N,12,3)
    z0, z1 = p0[..., 2], p1[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.clip((near - z0) / (z1 - z0), 0.0, 1.0)
    cross = (z0 - near) * (z1 - near) < 0
    pcross = p0 + f[..., None] * (p1 - p0)
    pts = np.concatenate([pc, pcross], axis=1)  # (N,20,3)
    ok = np.concatenate([pc[..., 2] >= near, cross], axis=1)
    z = np.where(ok, np.maximum(pts[..., 2], near), 1.0)
    u = K[0, 0] * pts[..., 0] / z + K[0, 2]
    v = K[1, 1] * pts[..., 1] / z + K[1, 2]
    big = 1e9
    x0 = np.where(ok, u, big).min(1)
    x1 = np.where(ok, u, -big).max(1)
    y0 = np.where(ok, v, big).min(1)
    y1 = np.where(ok, v, -big).max(1)
    nearest = np.where(ok, np.linalg.norm(pts, axis=2), big).min(1)
    rects = np.stack([np.floor(np.clip(x0, 0, width)), np.floor(np.clip(y0, 0, height)),
                      np.ceil(np.clip(x1, 0, width)), np.ceil(np.clip(y1, 0, height))], 1).astype(int)
    visible = ok.any(1) & (x1 >= 0) & (x0 <= width) & (y1 >= 0) & (y0 <= height) & (nearest <= max_range)
    return rects, visible


class MaskRenderer:
    def __init__(self, caster: WorldCaster, camera: CameraModel, stride: int = 4) -> None:
        self.caster = caster
        self.camera = camera
        self.stride = stride
        self._dirs = camera.ray_directions().astype(np.float32)
        k = camera.intrinsics
        s = stride
        self._bh, self._bw = -(-k.height // s), -(-k.width // s)
        # the coarse sample of block (by, bx): the pixel nearest the block centre (inside the image)
        cy = np.minimum(np.arange(self._bh) * s + s // 2, k.height - 1)
        cx = np.minimum(np.arange(self._bw) * s + s // 2, k.width - 1)
        self._coarse_idx = (cy[:, None] * k.width + cx[None, :]).ravel()
        # pixel -> its block
        py, px = np.meshgrid(np.arange(k.height) // s, np.arange(k.width) // s, indexing="ij")
        self._block_of_pixel = (py * self._bw + px).ravel()
        self._no_box_kinds = frozenset({"building"})

    def _cast(self, T_world_camera: np.ndarray, t: float, idx: np.ndarray | None = None):
        dirs = self._dirs if idx is None else self._dirs[idx]
        return self.caster.cast(T_world_camera[:3, 3], rotate(dirs, T_world_camera[:3, :3]), t, normals=False)

    def render(self, T_world_camera: np.ndarray, t: float, corners: np.ndarray | None = None) -> Masks:
        """Coarse grid + exact rays where needed (module doc). ``corners``: (N,8,3) world box corners of the
        objects whose pixels must be exact (every object but buildings); None: taken from the caster (static
        objects and the actors at time t)."""
        if self.stride <= 1:
            return self.render_raycast(T_world_camera, t)
        k = self.camera.intrinsics
        bh, bw, s = self._bh, self._bw, self.stride
        coarse = self._cast(T_world_camera, t, self._coarse_idx)
        valid = coarse.t <= self.camera.max_range
        c_inst = np.where(valid, coarse.instance, 0).reshape(bh, bw)
        c_sem = np.where(valid, coarse.semantic, 0).reshape(bh, bw)
        c_depth = np.where(valid, coarse.t, np.inf).astype(np.float32).reshape(bh, bw)
        key = c_inst.astype(np.int64) << 16 | c_sem
        pad = np.pad(key, 1, mode="edge")
        uniform = np.ones((bh, bw), bool)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                uniform &= pad[dy:dy + bh, dx:dx + bw] == key
        refine = ~uniform
        if corners is None:
            corners = self.caster.object_corners(t, exclude_kinds=self._no_box_kinds)
        if len(corners):
            rects, vis = projected_rects(corners, np.linalg.inv(T_world_camera), k.K, k.width, k.height,
                                         max_range=self.camera.max_range)
            for x0, y0, x1, y1 in rects[vis]:
                refine[max(y0 // s - 1, 0):min(-(-y1 // s) + 1, bh), max(x0 // s - 1, 0):min(-(-x1 // s) + 1, bw)] = True
        instance = c_inst.ravel()[self._block_of_pixel].astype(np.int32)
        semantic = c_sem.ravel()[self._block_of_pixel].astype(np.int32)
        depth = c_depth.ravel()[self._block_of_pixel]
        idx = np.flatnonzero(refine.ravel()[self._block_of_pixel])
        if len(idx):
            fine = self._cast(T_world_camera, t, idx)
            ok = fine.t <= self.camera.max_range
            instance[idx] = np.where(ok, fine.instance, 0)
            semantic[idx] = np.where(ok, fine.semantic, 0)
            depth[idx] = np.where(ok, fine.t, np.inf)
        shape = (k.height, k.width)
        return Masks(instance.reshape(shape), semantic.reshape(shape), depth.reshape(shape))

    def render_raycast(self, T_world_camera: np.ndarray, t: float) -> Masks:
        """The reference: one ray through every pixel centre."""
        k = self.camera.intrinsics
        hits = self._cast(T_world_camera, t)
        valid = hits.t <= self.camera.max_range
        shape = (k.height, k.width)
        instance = np.where(valid, hits.instance, 0).astype(np.int32).reshape(shape)
        semantic = np.where(valid, hits.semantic, 0).astype(np.int32).reshape(shape)
        depth = np.where(valid, hits.t, np.inf).astype(np.float32).reshape(shape)
        return Masks(instance, semantic, depth)
