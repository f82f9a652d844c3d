"""Simulator throughput, today's simulator against the one before (issue 14), in the same run.

A simulator frame = one HDL-32E sweep + the camera masks + the simulated detector, what each agent process
computes per frame. Measured on the default demo's world, routes and cameras (urbansg.demo.DemoConfig: procedural
city, seed 14, 5x5 blocks, four 256x144 cameras) and, with --osm, on the Oxford world (one 640x360 camera, as before).

"before" is the previous simulator's per-frame work, kept here verbatim (``_Legacy``): the LiDAR directions
rotated by a BLAS matrix product, one ray per camera pixel, the actors' ray-casting scene rebuilt for every
cast, surface normals for the camera rays. "now" is ``Simulation.frame``: the same LiDAR rays rotated without
BLAS, camera masks from a coarse ray grid plus exact rays at label edges and inside the projected boxes of
non-building objects (sim/camera.py; tests/urbansg/sources/sim/test_masks.py checks them against one ray per pixel), one actor
scene per frame.

Run: .venv/bin/python bench/bench_sim.py [--frames N] [--osm PATH]
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from urbansg.sources.sim.detector import instance_views


class _Legacy:
    """The simulator's frame before issue 14 (sim/run.py, sim/lidar.py, sim/camera.py, sim/raycast.py)."""

    def __init__(self, sim) -> None:
        from urbansg.sources.sim.raycast import _Scene

        self.sim = sim
        self.static = sim.caster.static
        self._Scene = _Scene
        self.lidar_dirs = sim.lidar.model.directions()  # float64, as before
        self.cam_dirs = [c.ray_directions() for c in sim.cameras]

    def cast(self, origins, directions, t, with_normals=True):
        caster = self.sim.caster
        directions = np.asarray(directions, np.float32)
        origins = np.broadcast_to(np.asarray(origins, np.float32), directions.shape)
        rays = np.ascontiguousarray(np.hstack([origins, directions]), dtype=np.float32)
        t_s, prim_s, n_s = self.static.cast(rays, caster.nthreads)
        dyn = self._Scene(caster.actor_mesh(t, origins[0].astype(np.float64)))  # rebuilt per cast
        t_d, prim_d, n_d = dyn.cast(rays, caster.nthreads)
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
        return t_hit, semantic, instance, cos_inc

    def sweep(self, T_world_lidar, t, rng):
        from urbansg.core.classes import pack_labels

        m, lidar = self.sim.lidar.model, self.sim.lidar
        dirs_w = (self.lidar_dirs @ T_world_lidar[:3, :3].T).astype(np.float32)
        t_hit, sem_all, inst_all, cos_inc = self.cast(T_world_lidar[:3, 3], dirs_w, t)
        r = t_hit.astype(np.float64)
        keep = np.isfinite(r) & (r <= m.max_range) & (r >= m.min_range)
        if m.dropout > 0:
            keep &= rng.random(len(r)) >= m.dropout
        idx = np.flatnonzero(keep)
        rk = r[idx]
        if m.range_noise_std > 0:
            rk = rk + rng.normal(0.0, m.range_noise_std, len(idx))
        xyz = self.lidar_dirs[idx] * rk[:, None]
        sem = sem_all[idx]
        intensity = np.clip(lidar._refl[np.clip(sem, 0, 255)] * (0.3 + 0.7 * cos_inc[idx]), 0, 1)
        return np.column_stack([xyz, intensity]).astype(np.float32), pack_labels(sem, inst_all[idx])

    def render(self, c: int, T_world_camera, t):
        cam = self.sim.cameras[c]
        k = cam.intrinsics
        dirs_w = self.cam_dirs[c] @ T_world_camera[:3, :3].T
        t_hit, sem, inst, _ = self.cast(T_world_camera[:3, 3], dirs_w, t)
        valid = t_hit <= cam.max_range
        shape = (k.height, k.width)
        return np.where(valid, inst, 0).astype(np.int32).reshape(shape), np.where(valid, sem, 0).astype(np.int32).reshape(shape)

    def frame(self, i: int, k: int, detector) -> None:
        sim = self.sim
        t = float(sim.stamps(i)[k])
        T_world_vehicle = sim.routes[i].T_world_vehicle(t)
        self.sweep(T_world_vehicle @ sim.T_vehicle_lidar, t, np.random.default_rng([sim.config.seed, i, k]))
        boxes = sim.boxes_at(t)
        for c, cam in enumerate(sim.cameras):
            T_world_camera = T_world_vehicle @ cam.T_vehicle_camera
            instance, _ = self.render(c, T_world_camera, t)
            views = instance_views(instance, boxes, np.linalg.inv(T_world_camera), cam.intrinsics.K)
            detector.detect(cam.camera_id, views, instance.shape, frame=k)


def _measure(sim, frames: list[tuple[int, int]], rounds: int) -> dict:
    """Old and new interleaved (round by round) over the same frames, so load changes hit both alike."""
    legacy = _Legacy(sim)
    dets = {i: sim.detector(i) for i, _ in frames}
    legacy.frame(*frames[0], dets[frames[0][0]])  # warm-up
    sim.frame(*frames[0], dets[frames[0][0]])
    spent = {"before": 0.0, "now": 0.0}
    lidar = {"before": 0.0, "now": 0.0}
    for _ in range(rounds):
        t0 = time.perf_counter()
        for i, k in frames:
            legacy.frame(i, k, dets[i])
        t1 = time.perf_counter()
        for i, k in frames:
            sim.frame(i, k, dets[i])
        t2 = time.perf_counter()
        spent["before"] += t1 - t0
        spent["now"] += t2 - t1
        t3 = time.perf_counter()  # the LiDAR alone
        for i, k in frames:
            t = float(sim.stamps(i)[k])
            legacy.sweep(sim.gt_T_world_lidar(i, t), t, np.random.default_rng(0))
        t4 = time.perf_counter()
        for i, k in frames:
            t = float(sim.stamps(i)[k])
            sim.lidar.sweep(sim.gt_T_world_lidar(i, t), t, np.random.default_rng(0))
        t5 = time.perf_counter()
        lidar["before"] += t4 - t3
        lidar["now"] += t5 - t4
    n = rounds * len(frames)
    return {"frames_per_s_before": n / spent["before"], "frames_per_s_now": n / spent["now"],
            "ratio": spent["before"] / spent["now"], "lidar_sweeps_per_s_before": n / lidar["before"],
            "lidar_sweeps_per_s_now": n / lidar["now"], "lidar_ratio": lidar["before"] / lidar["now"],
            "frames_measured": n}


def main(argv=None) -> dict:
    from urbansg.sources.spec import build_simulation

    ap = argparse.ArgumentParser()
    default_osm = Path(os.environ.get("URBANSG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")) / "osm" / "oxford_2015.osm"
    ap.add_argument("--frames", "--sweeps", type=int, default=30, help="frames per round (spread over the agents' routes)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--osm", default=str(default_osm) if default_osm.exists() else None,
                    help="also measure the Oxford world (OSM file), one 640x360 camera (default: if present)")
    ap.add_argument("--no-osm", action="store_true")
    args = ap.parse_args(argv)
    if args.no_osm:
        args.osm = None
    from urbansg.demo import DemoConfig

    runs = {"demo": DemoConfig().spec()}  # the default demo's city, routes and cameras
    if args.osm:
        runs["oxford"] = f"sim:osm:{args.osm}?seed=1&agents=1&frames=600&cameras=1&width=640&height=360"
    results = {}
    load0 = os.getloadavg()
    for name, spec in runs.items():
        sim = build_simulation(spec)
        frames = [(j % sim.n_agents, int(k)) for j, k in
                  enumerate(np.linspace(0, sim.config.frames - 1, args.frames).astype(int))]
        r = _measure(sim, frames, args.rounds)
        results[name] = r
        cams = f"{len(sim.cameras)} x {sim.config.camera_width}x{sim.config.camera_height}"
        print(f"{name}: {len(sim.world.mesh.triangles)} triangles, {len(sim.world.objects)} objects, "
              f"{len(sim.world.actors)} actors; {cams} cameras; {r['frames_measured']} frames each way")
        print(f"  simulator frames (sweep + masks + detector): before {r['frames_per_s_before']:.1f}/s, "
              f"now {r['frames_per_s_now']:.1f}/s, ratio {r['ratio']:.2f}x")
        print(f"  LiDAR sweeps alone: before {r['lidar_sweeps_per_s_before']:.1f}/s, now {r['lidar_sweeps_per_s_now']:.1f}/s, "
              f"ratio {r['lidar_ratio']:.2f}x")
    load1 = os.getloadavg()
    print(f"cores: {os.cpu_count()}; load average (1 min) {load0[0]:.2f} at the start, {load1[0]:.2f} at the end")
    results["load_average_1min"] = [load0[0], load1[0]]
    return results


if __name__ == "__main__":
    main()
