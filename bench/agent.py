"""Agent pipeline throughput and quality.

Speed (default): frames/s on the real KITTI scans (~120k points, label-derived detector) and on
simulated HDL-32E sweeps in the Oxford world (simulated detections, four cameras), split into
preprocessing / odometry / perception, for GICP with 2 threads against VGICP and against 1 thread.
Frames are generated before timing, so the simulator's cost is not counted.

Quality (--eval): odometry drift over ~1 km of a simulated Oxford route (evo RPE per 100 m and the
end-point error), static-object precision/recall against the simulator's ground truth, tracker
identity switches (and the simulated tracker's, for reference).

    .venv/bin/python -m bench.agent [--eval] [--drift-frames 1250] [--sim-frames 60]
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from agent.config import AgentConfig, OdometryConfig, PreprocessConfig
from agent.detectors.semantic_kitti import LabelDetector
from agent.detectors.sim import SimulatedDetector
from agent.runner import run

DATA = Path(os.environ.get("URBANSG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
OXFORD = f"sim:osm:{DATA / 'osm' / 'oxford_2015.osm'}?seed=1"


class Frames:
    def __init__(self, frames, name):
        self.frames, self.name = frames, name

    def __len__(self):
        return len(self.frames)

    def __iter__(self):
        return iter(self.frames)


def variants() -> dict[str, AgentConfig]:
    one = 1
    return {
        "GICP, 2 threads": AgentConfig(),
        "VGICP, 2 threads": AgentConfig(odometry=OdometryConfig(registration_type="VGICP")),
        "GICP, 1 thread": AgentConfig(odometry=OdometryConfig(num_threads=one), preprocess=PreprocessConfig(num_threads=one)),
    }


def measure(name: str, frames: Frames, detector, repeats: int = 3) -> dict[str, tuple[float, dict]]:
    out = {}
    for label, config in variants().items():
        best, best_cpu = None, None
        for _ in range(repeats):  # the machine is shared: keep the better of the runs
            cpu0 = time.process_time()
            summary = run(frames, config, detector() if detector else None)
            cpu = time.process_time() - cpu0
            if best is None or summary.wall_s < best.wall_s:
                best, best_cpu = summary, cpu
        per_frame = {k: 1e3 * v / best.frames for k, v in best.stage_s.items()}
        cpu_ms = 1e3 * best_cpu / best.frames
        out[label] = (best.frames_per_s, per_frame, cpu_ms)
        print(f"{name:>28} | {label:<16} | {best.frames_per_s:6.1f} frames/s | "
              + " ".join(f"{k} {v:5.1f} ms" for k, v in per_frame.items())
              + f" | CPU {cpu_ms:5.1f} ms/frame | {best.keyframes} kf, {best.static_observations} static, "
              f"{best.dynamic_observations} dynamic")
    base = out["GICP, 2 threads"][0]
    print(f"{'':>28} | ratio GICP/VGICP {base / out['VGICP, 2 threads'][0]:.2f}x, "
          f"2 threads / 1 thread {base / out['GICP, 1 thread'][0]:.2f}x (wall frames/s)")
    return out


def speed(sim_frames: int) -> None:
    from datasets.kitti import KittiSequence
    from datasets.spec import open_dataset

    kitti = []
    for seq in ("07", "09"):
        source = KittiSequence(DATA / "kitti_mini" / seq)
        kitti += [source.frame(i) for i in range(len(source))]
    print(f"KITTI: {len(kitti)} scans, {np.mean([len(f.points) for f in kitti]):.0f} points each")
    # the two sequences are separate drives: run each through its own pipeline and sum
    for seq, frames in (("07", kitti[:10]), ("09", kitti[10:])):
        measure(f"KITTI {seq} (labels detector)", Frames(frames, seq), LabelDetector)
    t0 = time.perf_counter()
    sim = list(open_dataset(OXFORD, agent=0, agents=1, frames=sim_frames, width=320, height=180))
    print(f"Oxford sim: {len(sim)} sweeps, {np.mean([len(f.points) for f in sim]):.0f} returns each, "
          f"4 cameras 320x180 (generated in {time.perf_counter() - t0:.0f} s, not timed)")
    measure("Oxford sim (sim detector)", Frames(sim, "oxford"), SimulatedDetector)


def evaluate(drift_frames: int, quality_frames: int) -> None:
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    from agent.evaluation import endpoint_drift, identity_switches, nearest_actor, static_precision_recall, to_world
    from datasets.spec import open_dataset

    source = open_dataset(OXFORD, agent=0, agents=1, frames=drift_frames, cameras=0)
    gt, results = [], []
    t0 = time.perf_counter()

    def keep(result):
        results.append(result.T_odom_lidar)

    frames = _recording(source, gt)
    summary = run(frames, AgentConfig(), None, None, on_frame=keep)
    drift = endpoint_drift(results, gt)
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=100, delta_unit=metrics.Unit.meters, all_pairs=False)
    rpe.process_data((PosePath3D(poses_se3=[np.linalg.inv(gt[0]) @ T for T in gt]), PosePath3D(poses_se3=results)))
    rpe_mean = rpe.get_statistic(metrics.StatisticsType.mean)
    print(f"odometry drift, Oxford route: {drift.distance_m:.0f} m in {summary.frames} frames, end error "
          f"{drift.end_error_m:.1f} m = {drift.percent:.2f} % of distance; RPE per 100 m: mean {rpe_mean:.2f} m "
          f"({rpe_mean:.2f} %); {summary.odometry_failures} failed frames; {time.perf_counter() - t0:.0f} s")

    source = open_dataset(OXFORD, agent=0, agents=1, frames=quality_frames, width=320, height=180)
    sim = source.sim
    frames = list(source)
    res = []
    run(Frames(frames, "oxford"), AgentConfig(), SimulatedDetector(), None, on_frame=res.append)
    observed, visible, sightings, reference = [], set(), [], []
    for r, f in zip(res, frames):
        for o in r.dynamic:
            actor = nearest_actor(sim, f.stamp, to_world(f.gt_T_world_lidar, o.centroid)[0])
            if actor is not None:
                sightings.append((f.index, o.camera_id, actor, o.track_id))
        for c in f.cameras:
            for d in f.detections[c.camera_id]:
                if d.track_id is not None:
                    ids, n = np.unique(c.instance_mask[d.mask], return_counts=True)
                    reference.append((f.index, c.camera_id, int(ids[n.argmax()]), d.track_id))
        if r.keyframe_seq is None:
            continue
        observed += [(o.label, to_world(f.gt_T_world_lidar, o.centroid)[0]) for o in r.static]
        for c in f.cameras:
            ids, counts = np.unique(c.instance_mask, return_counts=True)
            visible |= {int(i) for i, n in zip(ids, counts) if i and n >= 0.005 * c.instance_mask.size}
    pr = static_precision_recall(observed, sim.world.objects, visible)
    switches, matched = identity_switches(sightings)
    ref_switches, ref_matched = identity_switches(reference)
    print(f"static objects ({len(frames)} frames): precision {pr.precision:.2f} ({pr.true_positives}/{pr.observations}), "
          f"recall {pr.recall:.2f} ({pr.found}/{pr.visible} visible at keyframes)")
    print(f"tracker: {switches} identity switches in {matched} sightings of moving actors "
          f"(simulated tracker, id_switch 0.02/frame: {ref_switches} in {ref_matched})")


def _recording(source, gt: list) -> Frames:
    """Frames generated lazily (a 1 km run does not fit comfortably in memory), recording ground truth."""

    class Lazy:
        name = source.name

        def __len__(self):
            return len(source)

        def __iter__(self):
            for frame in source:
                gt.append(frame.gt_T_world_lidar)
                yield frame

    return Lazy()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--eval", action="store_true", help="quality instead of speed")
    ap.add_argument("--sim-frames", type=int, default=60)
    ap.add_argument("--drift-frames", type=int, default=1250, help="8 m/s at 10 Hz: 1250 frames = 1 km")
    ap.add_argument("--quality-frames", type=int, default=300)
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores (shared with other jobs; figures vary run to run)")
    if args.eval:
        evaluate(args.drift_frames, args.quality_frames)
    else:
        speed(args.sim_frames)


if __name__ == "__main__":
    main()
