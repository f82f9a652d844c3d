"""Ground-truth export of a run: trajectories (TUM), static objects, junction clusters, dynamic tracks.

JSON files carry a versioned header: {"format": "urbansg.sim.<what>", "version": 1, "frame": "world", ...}.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from urbansg.core.classes import CLASS_NAMES
from urbansg.sources.tum import write_tum
from urbansg.sources.sim.run import Simulation

GT_VERSION = 1


def _header(what: str, sim: Simulation) -> dict:
    lay = sim.world.layout
    return {"format": f"urbansg.sim.{what}", "version": GT_VERSION, "frame": "world", "world": lay.name,
            "projection": lay.projection, "origin_latlon": lay.origin_latlon, "seed": sim.world.seed}


def static_objects_doc(sim: Simulation) -> dict:
    objs = [{"id": o.id, "kind": o.kind, "class_id": o.semantic, "class_name": CLASS_NAMES[o.semantic],
             "center": [round(float(v), 4) for v in o.center], "size": [round(float(v), 4) for v in o.size],
             "yaw": round(o.yaw, 6)} for o in sim.world.objects]
    return {**_header("static_objects", sim), "box": "center xyz, size = length (along yaw), width, height", "objects": objs}


def intersections_doc(sim: Simulation) -> dict:
    js = [{"id": j.id, "xy": [round(float(v), 3) for v in j.xy], "osm_nodes": [int(n) for n in j.nodes]}
          for j in sim.world.junctions]
    return {**_header("intersections", sim), "cluster": "single linkage over junction nodes (>=3 counted arms)",
            "intersections": js}


def dynamic_tracks_doc(sim: Simulation, t0: float, t1: float, rate_hz: float = 10.0) -> dict:
    times = np.arange(t0, t1 + 1e-9, 1.0 / rate_hz)
    tracks = []
    for a in sim.world.actors:
        xy, yaw = a.state(times)
        tracks.append({"id": a.id, "kind": a.kind, "class_id": a.semantic, "size": list(a.size),
                       "samples": np.round(np.column_stack([times, xy, yaw]), 4).tolist()})
    return {**_header("dynamic_tracks", sim), "sample": "t x y yaw", "tracks": tracks}


def export_ground_truth(sim: Simulation, out: str | Path) -> Path:
    gt = Path(out) / "gt"
    (gt / "trajectories").mkdir(parents=True, exist_ok=True)
    t_min, t_max = np.inf, -np.inf
    for i in range(sim.n_agents):
        stamps = sim.stamps(i)
        t_min, t_max = min(t_min, stamps[0]), max(t_max, stamps[-1])
        poses = np.array([sim.gt_T_world_lidar(i, float(t)) for t in stamps])
        write_tum(gt / "trajectories" / f"{sim.agent_id(i)}.tum", stamps, poses)
    (gt / "static_objects.json").write_text(json.dumps(static_objects_doc(sim)))
    (gt / "intersections.json").write_text(json.dumps(intersections_doc(sim), indent=1))
    (gt / "dynamic_tracks.json").write_text(json.dumps(dynamic_tracks_doc(sim, float(t_min), float(t_max))))
    return gt
