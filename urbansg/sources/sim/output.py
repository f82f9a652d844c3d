"""Writes a run to disk: per agent KITTI-like scans and labels, camera masks, detections; plus ground truth.

<out>/<agent>/velodyne/NNNNNN.bin   float32 x y z intensity (sensor frame)
<out>/<agent>/labels/NNNNNN.label   uint32 class | instance << 16
<out>/<agent>/masks/NNNNNN.npz      <camera>_instance, <camera>_class (int32 HxW), <camera>_det (packed bits)
<out>/<agent>/detections/NNNNNN.json
<out>/<agent>/times.txt, cameras.json (intrinsics, T_lidar_camera)
<out>/gt/...                        see sim.groundtruth
<out>/world.png                     top-down view
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from urbansg.sources.base import Frame
from urbansg.sources.sim.groundtruth import export_ground_truth
from urbansg.sources.sim.render import render_topdown
from urbansg.sources.sim.run import Simulation


@dataclass(frozen=True)
class RunSummary:
    out: Path
    agents: int
    frames: int
    points: int
    detections: int


def write_frame(agent_dir: Path, frame: Frame) -> int:
    name = f"{frame.index:06d}"
    frame.points.astype(np.float32).tofile(agent_dir / "velodyne" / f"{name}.bin")
    if frame.labels is not None:
        frame.labels.astype(np.uint32).tofile(agent_dir / "labels" / f"{name}.label")
    arrays, dets_doc, n_det = {}, {}, 0
    for cam in frame.cameras:
        arrays[f"{cam.camera_id}_instance"] = cam.instance_mask
        arrays[f"{cam.camera_id}_class"] = cam.class_mask
        dets = (frame.detections or {}).get(cam.camera_id, ())
        if dets:
            arrays[f"{cam.camera_id}_det"] = np.packbits(np.stack([d.mask for d in dets]), axis=-1)
        dets_doc[cam.camera_id] = [{"label": d.label, "score": round(d.score, 4), "box_xyxy": [round(v, 2) for v in d.box_xyxy],
                                    "track_id": d.track_id} for d in dets]
        n_det += len(dets)
    if arrays:
        np.savez_compressed(agent_dir / "masks" / f"{name}.npz", **arrays)
        (agent_dir / "detections" / f"{name}.json").write_text(json.dumps(dets_doc))
    return n_det


def write_run(sim: Simulation, out: str | Path, progress=None) -> RunSummary:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n_frames = n_points = n_det = 0
    for i in range(sim.n_agents):
        agent_dir = out / sim.agent_id(i)
        for sub in ("velodyne", "labels", "masks", "detections"):
            (agent_dir / sub).mkdir(parents=True, exist_ok=True)
        stamps = []
        for frame in sim.frames(i):
            n_det += write_frame(agent_dir, frame)
            n_points += len(frame.points)
            n_frames += 1
            stamps.append(frame.stamp)
            if progress is not None:
                progress(1)
        (agent_dir / "times.txt").write_text("".join(f"{t:.6f}\n" for t in stamps))
        cams = [{"camera_id": c.camera_id, "fx": c.intrinsics.fx, "fy": c.intrinsics.fy, "cx": c.intrinsics.cx,
                 "cy": c.intrinsics.cy, "width": c.intrinsics.width, "height": c.intrinsics.height,
                 "T_lidar_camera": (np.linalg.inv(sim.T_vehicle_lidar) @ c.T_vehicle_camera).round(9).tolist()}
                for c in sim.cameras]
        (agent_dir / "cameras.json").write_text(json.dumps({"format": "urbansg.sim.cameras", "version": 1, "cameras": cams}, indent=1))
    export_ground_truth(sim, out)
    render_topdown(sim, out / "world.png")
    return RunSummary(out, sim.n_agents, n_frames, n_points, n_det)
