"""Ray casting against the world at a time: static mesh (built once) plus actors placed at that time."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from sim.geometry import Mesh, MeshBuilder
from sim.world import World


@dataclass(frozen=True)
class Hits:
    t: np.ndarray  # (N,) distance along the (unit) ray, inf = no hit
    semantic: np.ndarray  # (N,) int32, 0 where no hit
    instance: np.ndarray  # (N,) int32
    cos_incidence: np.ndarray  # (N,) |cos| between ray and surface normal


class _Scene:
    def __init__(self, mesh: Mesh) -> None:
        self.mesh = mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        if len(mesh.triangles):
            self.scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))

    def cast(self, rays: np.ndarray, nthreads: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not len(self.mesh.triangles):
            n = len(rays)
            return np.full(n, np.inf, np.float32), np.zeros(n, np.int64), np.zeros((n, 3), np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        return ans["t_hit"].numpy(), prim, ans["primitive_normals"].numpy()


class WorldCaster:
    """Casts rays at the static world and at the moving actors where they are at time t."""

    def __init__(self, world: World, nthreads: int = 0, actor_radius: float = 120.0, ego_clearance: float = 2.5) -> None:
        self.world = world
        self.nthreads = nthreads
        self.actor_radius = actor_radius
        # an actor that overlaps the sensor would blind it; real traffic keeps its distance
        self.ego_clearance = ego_clearance
        self.static = _Scene(world.mesh)
        self.actors = ActorTable(world.actors)

    def actor_mesh(self, t: float, center: np.ndarray) -> Mesh:
        if not len(self.world.actors):
            return MeshBuilder().build()
        xy, yaw = self.actors.states(t)
        d = np.hypot(xy[:, 0] - center[0], xy[:, 1] - center[1])
        near = np.flatnonzero((d <= self.actor_radius) & (d >= self.ego_clearance))
        return _boxes_mesh(xy[near], yaw[near], self.actors.size[near], self.actors.semantic[near], self.actors.ids[near])

    def cast(self, origins: np.ndarray, directions: np.ndarray, t: float) -> Hits:
        """origins (N,3) or (3,), unit directions (N,3), world frame."""
        directions = np.asarray(directions, np.float32)
        origins = np.broadcast_to(np.asarray(origins, np.float32), directions.shape)
        rays = np.ascontiguousarray(np.hstack([origins, directions]), dtype=np.float32)
        t_s, prim_s, n_s = self.static.cast(rays, self.nthreads)
        dyn = _Scene(self.actor_mesh(t, origins[0].astype(np.float64)))
        t_d, prim_d, n_d = dyn.cast(rays, self.nthreads)
        use_d = t_d < t_s
        t_hit = np.where(use_d, t_d, t_s)
        hit = np.isfinite(t_hit)
        semantic = np.zeros(len(rays), np.int32)
        instance = np.zeros(len(rays), np.int32)
        s_idx = hit & ~use_d
        semantic[s_idx] = self.static.mesh.semantic[prim_s[s_idx]]
        instance[s_idx] = self.static.mesh.instance[prim_s[s_idx]]
        if use_d.any():
            semantic[use_d] = dyn.mesh.semantic[prim_d[use_d]]
            instance[use_d] = dyn.mesh.instance[prim_d[use_d]]
        normals = np.where(use_d[:, None], n_d, n_s)
        cos_inc = np.abs(np.einsum("ij,ij->i", normals, directions))
        return Hits(t_hit, semantic, instance, cos_inc)


class ActorTable:
    """All actors' loop paths concatenated, so every actor's pose at t costs one vectorised lookup."""

    def __init__(self, actors) -> None:
        self.ids = np.array([a.id for a in actors], np.int32)
        self.semantic = np.array([a.semantic for a in actors], np.int32)
        self.size = np.array([a.size for a in actors], np.float64).reshape(-1, 3)
        self.speed = np.array([a.speed for a in actors])
        self.s0 = np.array([a.s0 for a in actors])
        self.length = np.array([a.path.length for a in actors])
        self.window = np.array([0.5 if a.kind == "pedestrian" else 2.0 for a in actors])
        offsets, s_all, xy_all, base = [], [], [], 0.0
        for a in actors:
            offsets.append(base)
            s_all.append(a.path.s + base)
            xy_all.append(a.path.xy)
            base += a.path.length + 1.0  # gap keeps neighbouring paths apart in the concatenation
        self.offset = np.array(offsets)
        self.s_all = np.concatenate(s_all) if actors else np.zeros(0)
        self.xy_all = np.concatenate(xy_all) if actors else np.zeros((0, 2))

    def _at(self, s_local: np.ndarray) -> np.ndarray:
        s = self.offset + np.clip(s_local, 0.0, self.length)
        return np.stack([np.interp(s, self.s_all, self.xy_all[:, 0]), np.interp(s, self.s_all, self.xy_all[:, 1])], -1)

    def states(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Same answer as Actor.state for every actor: (xy (A,2), yaw (A,))."""
        s = np.mod(self.s0 + self.speed * t, self.length)
        d = self._at(s + self.window) - self._at(s - self.window)
        return self._at(s), np.arctan2(d[:, 1], d[:, 0])


_UNIT_BOX = np.array([[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1]]) / 2.0


def _boxes_mesh(xy, yaw, size, semantic, ids) -> Mesh:
    from sim.geometry import _BOX_TRIS

    n = len(xy)
    local = _UNIT_BOX[None] * size[:, None, :]  # (n,8,3)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] - s * local[..., 1] + xy[:, :1]
    y = s * local[..., 0] + c * local[..., 1] + xy[:, 1:]
    z = local[..., 2] + size[:, 2:3] / 2
    verts = np.stack([x, y, z], -1).reshape(-1, 3).astype(np.float32)
    tris = (_BOX_TRIS[None] + 8 * np.arange(n)[:, None, None]).reshape(-1, 3).astype(np.int32)
    return Mesh(verts, tris, np.repeat(semantic, 12).astype(np.int32), np.repeat(ids, 12).astype(np.int32))
