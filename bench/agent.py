"""Agent pipeline throughput and quality.

Speed (default): frames/s on the real KITTI scans (~120k points, label-derived detector) and on
simulated HDL-32E sweeps in the Oxford world (simulated detections, four cameras), split into
preprocessing / odometry / perception, for the current defaults, two variants (2 small_gicp threads,
VGICP) and the previous pipeline (``previous_config``), all in the same run; frames/s and CPU are also
given as ratios against the previous pipeline. Frames are loaded or generated before timing. The floor in the
same run: small_gicp alone registering the same scans frame to frame (``small_gicp_floor``), against the CPU of the
agent's preprocessing + odometry stages and of its whole pipeline.

How it is measured (the 2 cores are shared with other jobs): each variant runs ``--repeats`` times and
the minimum is reported, separately for the wall time per frame, the process CPU time per frame
(``time.process_time``: all threads) and, per stage, its wall and thread CPU time (``time.thread_time``
of the thread that ran it; perception may run in a worker thread, overlapping odometry).

Quality (--eval): odometry drift over ~1 km of a simulated Oxford route (evo RPE per 100 m and the
end-point error), static-object precision/recall against the simulator's ground truth, tracker
identity switches (and the simulated tracker's, for reference).

    .venv/bin/python -m bench.agent [--eval] [--drift-frames 1250] [--sim-frames 60] [--repeats 3]

``main(argv) -> dict`` returns the figures (``{"speed": {dataset: {variant: figures}}}`` or ``{"quality": ...}``).
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from urbansg.core.agent_config import AgentConfig, OdometryConfig, PerceptionConfig, PreprocessConfig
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


def previous_config() -> AgentConfig:
    """The pipeline before the speed work (selectable for comparison): outlier removal on every scan,
    GICP on the 0.2 m voxels (the outlier k-d tree reused for covariances), perception after odometry,
    2 small_gicp threads."""
    return AgentConfig(preprocess=PreprocessConfig(lazy_outliers=False, num_threads=2),
                       odometry=OdometryConfig(voxel_size_m=0.0, num_neighbors=20, num_threads=2, wide_correspondence_m=0.0,
                                               degenerate_eigenvalue=0.0),
                       perception=PerceptionConfig(worker_thread=False))


def variants() -> dict[str, AgentConfig]:
    return {
        "current (defaults)": AgentConfig(),
        "current, 2 threads": AgentConfig(odometry=OdometryConfig(num_threads=2)),
        "current, VGICP": AgentConfig(odometry=OdometryConfig(registration_type="VGICP")),
        "previous": previous_config(),
    }


STAGES = ("preprocess", "odometry", "perception")


def measure(name: str, frames: Frames, detector, repeats: int = 3) -> dict[str, dict]:
    """Per variant, the minimum over ``repeats`` runs of: wall time per frame, process CPU per frame,
    and per stage its wall and thread-CPU time (each minimised on its own: the machine is shared, so
    the least disturbed run is the best estimate of the cost)."""
    out = {}
    for label, config in variants().items():
        runs = []
        for _ in range(repeats):
            cpu0 = time.process_time()
            summary = run(frames, config, detector() if detector else None)
            runs.append((summary, time.process_time() - cpu0))
        n = runs[0][0].frames
        wall = min(r.wall_s for r, _ in runs) / n
        figures = {"frames_per_s": 1.0 / wall, "wall_ms": 1e3 * wall,
                   "process_cpu_ms": 1e3 * min(c for _, c in runs) / n,
                   "stage_wall_ms": {k: 1e3 * min(r.stage_s[k] for r, _ in runs) / n for k in STAGES},
                   "stage_cpu_ms": {k: 1e3 * min(r.stage_cpu_s[k] for r, _ in runs) / n for k in STAGES},
                   "keyframes": runs[0][0].keyframes, "static": runs[0][0].static_observations,
                   "dynamic": runs[0][0].dynamic_observations, "frames": n}
        out[label] = figures
        print(f"{name:>28} | {label:<18} | {figures['frames_per_s']:5.1f} frames/s | wall "
              + " ".join(f"{k} {v:5.1f}" for k, v in figures["stage_wall_ms"].items())
              + " ms | thread CPU " + " ".join(f"{k} {v:5.1f}" for k, v in figures["stage_cpu_ms"].items())
              + f" ms | process CPU {figures['process_cpu_ms']:5.1f} ms/frame | {figures['keyframes']} kf, "
              f"{figures['static']} static, {figures['dynamic']} dynamic")
    base = out["previous"]
    for label, figures in out.items():
        figures["speedup_vs_previous"] = figures["frames_per_s"] / base["frames_per_s"]
        figures["cpu_ratio_vs_previous"] = base["process_cpu_ms"] / figures["process_cpu_ms"]
    print(f"{'':>28} | vs previous (same run): " + ", ".join(
        f"{label} {f['speedup_vs_previous']:.2f}x frames/s, {f['cpu_ratio_vs_previous']:.2f}x less CPU"
        for label, f in out.items() if label != "previous"))
    return out


def small_gicp_floor(frames, repeats: int = 3) -> dict:
    """The floor of the odometry stages: small_gicp alone registering the same scans frame to frame (its own
    preprocessing: the raw points voxelised on the agent's registration grid, the agent's neighbours for
    covariances; GICP with the agent's gate, one thread, the previous motion as the guess). Process CPU ms per
    frame, the minimum of ``repeats`` runs."""
    import small_gicp

    o = OdometryConfig()
    clouds = [np.ascontiguousarray(f.points[:, :3], dtype=np.float64) for f in frames]
    best = float("inf")
    for _ in range(repeats):
        c0 = time.process_time()
        target, delta = None, np.eye(4)
        for points in clouds:
            cloud, tree = small_gicp.preprocess_points(points, o.voxel_size_m, o.num_neighbors, o.num_threads)
            if target is not None:
                result = small_gicp.align(target[0], cloud, target[1], delta,
                                          max_correspondence_distance=o.max_correspondence_m, num_threads=o.num_threads)
                delta = np.asarray(result.T_target_source)
            target = (cloud, tree)
        best = min(best, time.process_time() - c0)
    return {"cpu_ms_per_frame": 1e3 * best / len(clouds)}


def _with_floor(name: str, frames: list, figures: dict, repeats: int) -> dict:
    floor = small_gicp_floor(frames, repeats)
    current = figures["current (defaults)"]
    odometry_cpu = current["stage_cpu_ms"]["preprocess"] + current["stage_cpu_ms"]["odometry"]
    floor["odometry_stages_vs_floor"] = odometry_cpu / floor["cpu_ms_per_frame"]
    floor["process_vs_floor"] = current["process_cpu_ms"] / floor["cpu_ms_per_frame"]
    print(f"{name:>28} | floor: small_gicp alone {floor['cpu_ms_per_frame']:.1f} ms CPU/frame; the agent's preprocessing "
          f"+ odometry {odometry_cpu:.1f} ms (x{floor['odometry_stages_vs_floor']:.2f}), its whole pipeline "
          f"{current['process_cpu_ms']:.1f} ms (x{floor['process_vs_floor']:.2f})")
    return {**figures, "floor_small_gicp_alone": floor}


def speed(sim_frames: int, repeats: int = 3) -> dict:
    from urbansg.sources.kitti import KittiSequence
    from urbansg.sources.spec import open_dataset

    results = {}
    for seq in ("07", "09"):  # separate drives: each through its own pipeline
        source = KittiSequence(DATA / "kitti_mini" / seq)
        frames = [source.frame(i) for i in range(len(source))]
        print(f"KITTI {seq}: {len(frames)} scans, {np.mean([len(f.points) for f in frames]):.0f} points each")
        figures = measure(f"KITTI {seq} (labels detector)", Frames(frames, seq), LabelDetector, repeats)
        results[f"kitti_{seq}"] = _with_floor(f"KITTI {seq}", frames, figures, repeats)
    if sim_frames > 0:
        t0 = time.perf_counter()
        sim = list(open_dataset(OXFORD, agent=0, agents=1, frames=sim_frames, width=320, height=180))
        print(f"Oxford sim: {len(sim)} sweeps, {np.mean([len(f.points) for f in sim]):.0f} returns each, "
              f"4 cameras 320x180 (generated in {time.perf_counter() - t0:.0f} s, not timed)")
        figures = measure("Oxford sim (sim detector)", Frames(sim, "oxford"), SimulatedDetector, repeats)
        results["oxford_sim"] = _with_floor("Oxford sim", sim, figures, repeats)
    return results


def evaluate(drift_frames: int, quality_frames: int) -> dict:
    from urbansg.sources.spec import open_dataset

    out = {}
    if drift_frames > 0:
        out.update(drift(drift_frames))
    if quality_frames > 0:
        source = open_dataset(OXFORD, agent=0, agents=1, frames=quality_frames, width=320, height=180)
        out.update(quality(list(source), source.sim))
    return out


def drift(drift_frames: int) -> dict:
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    from urbansg.evaluation.agent_run import endpoint_drift
    from urbansg.sources.spec import open_dataset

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
    return {"drift_distance_m": drift.distance_m, "drift_end_error_m": drift.end_error_m, "drift_percent": drift.percent,
            "rpe_per_100m_m": float(rpe_mean), "odometry_failures": summary.odometry_failures}


def quality(frames: list, sim, config: AgentConfig | None = None) -> dict:
    """Static precision/recall at keyframes and tracker identity switches on simulated frames.

    A sighting's ground-truth actor is found two ways: the actor nearest to its centroid (within 3 m),
    and the majority instance of its LiDAR points' simulated labels (exact, as the reference's majority
    instance of the detection's mask); a switch is a (camera, actor) whose track id changed since its
    previous sighting.
    """
    from scipy.spatial import cKDTree

    from urbansg.evaluation.agent_run import identity_switches, nearest_actor, static_precision_recall, to_world

    res = []
    run(Frames(frames, "oxford"), config or AgentConfig(), SimulatedDetector(), None, on_frame=res.append)
    observed, visible, sightings, by_label, reference = [], set(), [], [], []
    for r, f in zip(res, frames):
        tree = cKDTree(f.points[:, :3]) if r.dynamic else None
        for o in r.dynamic:
            actor = nearest_actor(sim, f.stamp, to_world(f.gt_T_world_lidar, o.centroid)[0])
            if actor is not None:
                sightings.append((f.index, o.camera_id, actor, o.track_id))
            instance = (f.labels[tree.query(o.points)[1]] >> 16).astype(np.int64)  # the points are raw returns
            ids, n = np.unique(instance[instance > 0], return_counts=True)
            if len(ids) and n.max() >= 0.5 * len(instance):
                by_label.append((f.index, o.camera_id, int(ids[n.argmax()]), o.track_id))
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
    label_switches, label_matched = identity_switches(by_label)
    ref_switches, ref_matched = identity_switches(reference)
    print(f"static objects ({len(frames)} frames): precision {pr.precision:.2f} ({pr.true_positives}/{pr.observations}), "
          f"recall {pr.recall:.2f} ({pr.found}/{pr.visible} visible at keyframes)")
    print(f"tracker: {switches} identity switches in {matched} sightings matched to the nearest actor; "
          f"{label_switches} in {label_matched} matched by point labels (simulated tracker, id_switch 0.02/frame: "
          f"{ref_switches} in {ref_matched})")
    return {"static_precision": pr.precision, "static_recall": pr.recall, "identity_switches": switches,
            "tracked_sightings": matched, "identity_switches_by_labels": label_switches,
            "sightings_by_labels": label_matched, "reference_identity_switches": ref_switches,
            "reference_sightings": ref_matched}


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


def main(argv: list[str] | None = None) -> dict:
    """Runs the benchmark; returns its figures (speed: per dataset and variant, see ``measure``)."""
    ap = argparse.ArgumentParser(prog="python -m bench.agent")
    ap.add_argument("--eval", action="store_true", help="quality instead of speed")
    ap.add_argument("--sim-frames", type=int, default=60, help="simulated sweeps for the speed run (0: KITTI only)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per variant; the minimum is reported")
    ap.add_argument("--drift-frames", type=int, default=1250, help="8 m/s at 10 Hz: 1250 frames = 1 km (0: skip)")
    ap.add_argument("--quality-frames", type=int, default=300, help="0: skip")
    args = ap.parse_args(argv)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} (shared: wall figures vary run to "
          "run; thread/process CPU times are the steadier measure)")
    if args.eval:
        return {"quality": evaluate(args.drift_frames, args.quality_frames)}
    return {"speed": speed(args.sim_frames, args.repeats)}


if __name__ == "__main__":
    main()
