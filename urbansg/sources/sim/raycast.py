"""Ray casting against the world at a time: static mesh (built once) plus actors placed at that time."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from urbansg.core.errors import UsageError

try:
    import open3d as o3d
except ImportError:  # the [sim] extra: a vehicle or analyst install has no simulator
    raise UsageError("the simulator needs Open3D for ray casting: pip install 'urbansg[sim]'") from None

from urbansg.sources.sim.geometry import Mesh, MeshBuilder
from urbansg.sources.sim.world import World


def rotate(dirs: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N,3) float32 ``dirs @ R.T`` without BLAS (a multi-threaded BLAS call for an (N,3)x(3,3) product
    costs tens of ms on a busy machine; this is nine vectorised multiply-adds)."""
    R = np.asarray(R, np.float32)
    d = np.asarray(dirs, np.float32)
    out = np.empty((len(d), 3), np.float32)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    for i in range(3):
        out[:, i] = R[i, 0] * x + R[i, 1] * y + R[i, 2] * z
    return out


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
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=nthreads)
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
        self._dyn_cache: tuple | None = None  # (t, near actor indices, _Scene): one frame's sensors share it
        self._static_corners: dict = {}

    def object_corners(self, t: float, exclude_kinds=frozenset({"building"})) -> np.ndarray:
        """(N,8,3) world box corners of the static objects (kinds not excluded) and of every actor at time t."""
        key = frozenset(exclude_kinds)
        if key not in self._static_corners:
            from urbansg.sources.sim.geometry import box_corners

            self._static_corners[key] = np.array([box_corners(o.center, o.size, o.yaw) for o in self.world.objects
                                                  if o.kind not in key]).reshape(-1, 8, 3)
        static = self._static_corners[key]
        if not len(self.world.actors):
            return static
        xy, yaw = self.actors.states(t)
        size = self.actors.size
        local = _UNIT_BOX[None] * size[:, None, :]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        x = c * local[..., 0] - s * local[..., 1] + xy[:, :1]
        y = s * local[..., 0] + c * local[..., 1] + xy[:, 1:]
        z = local[..., 2] + size[:, 2:3] / 2
        return np.concatenate([static, np.stack([x, y, z], -1)], axis=0)

    def _actor_scene(self, t: float, center: np.ndarray) -> _Scene:
        """The actors near ``center`` at time t as a small scene; rebuilt only when t or that set changes
        (the LiDAR and the cameras of one frame share one)."""
        if not len(self.world.actors):
            near = np.zeros(0, np.int64)
        else:
            xy, _ = self.actors.states(t)
            d = np.hypot(xy[:, 0] - center[0], xy[:, 1] - center[1])
            near = np.flatnonzero((d <= self.actor_radius) & (d >= self.ego_clearance))
        c = self._dyn_cache
        if c is not None and c[0] == t and np.array_equal(c[1], near):
            return c[2]
        scene = _Scene(self.actor_mesh(t, center))
        self._dyn_cache = (t, near, scene)
        return scene

    def actor_mesh(self, t: float, center: np.ndarray) -> Mesh:
        if not len(self.world.actors):
            return MeshBuilder().build()
        xy, yaw = self.actors.states(t)
        d = np.hypot(xy[:, 0] - center[0], xy[:, 1] - center[1])
        near = np.flatnonzero((d <= self.actor_radius) & (d >= self.ego_clearance))
        return _boxes_mesh(xy[near], yaw[near], self.actors.size[near], self.actors.semantic[near], self.actors.ids[near])

    def cast(self, origins: np.ndarray, directions: np.ndarray, t: float, normals: bool = True) -> Hits:
        """origins (N,3) or (3,), unit directions (N,3), world frame. ``normals=False``: cos_incidence is
        not computed (zeros; cameras do not need it)."""
        directions = np.asarray(directions, np.float32)
        rays = np.empty((len(directions), 6), np.float32)
        rays[:, :3] = np.asarray(origins, np.float32)
        rays[:, 3:] = directions
        origin0 = rays[0, :3].astype(np.float64) if len(rays) else np.zeros(3)
        t_s, prim_s, n_s = self.static.cast(rays, self.nthreads)
        dyn = self._actor_scene(t, origin0)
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
        if not normals:
            return Hits(t_hit, semantic, instance, np.zeros(len(rays), np.float32))
        normals_ = np.where(use_d[:, None], n_d, n_s)
        cos_inc = np.abs(np.einsum("ij,ij->i", normals_, directions))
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
    from urbansg.sources.sim.geometry import _BOX_TRIS

    n = len(xy)
    local = _UNIT_BOX[None] * size[:, None, :]  # (n,8,3)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] - s * local[..., 1] + xy[:, :1]
    y = s * local[..., 0] + c * local[..., 1] + xy[:, 1:]
    z = local[..., 2] + size[:, 2:3] / 2
    verts = np.stack([x, y, z], -1).reshape(-1, 3).astype(np.float32)
    tris = (_BOX_TRIS[None] + 8 * np.arange(n)[:, None, None]).reshape(-1, 3).astype(np.int32)
    return Mesh(verts, tris, np.repeat(semantic, 12).astype(np.int32), np.repeat(ids, 12).astype(np.int32))
