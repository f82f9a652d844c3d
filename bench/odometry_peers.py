"""Odometry against a peer: the agent's LiDAR odometry next to kiss-icp on the same frames, same machine and threads.

Both get the raw sweeps: the agent's odometry with its preprocessing (outlier removal, 0.2 m voxels) timed in,
kiss-icp (``kiss_icp.kiss_icp.KissICP``, its default configuration: adaptive threshold, voxel = max range / 100)
with no deskewing (the simulator's and KITTI's sweeps here carry no per-point time). Registration threads are
set equal (``--threads``, default the agent's own small_gicp setting: 1). Per route: frames/s (wall), process CPU
ms per frame (the run of median wall time of ``--repeats``, interleaved), end-point drift in % of the distance, the largest position error (first poses aligned) and, on routes
of at least 200 m, evo's RPE per 100 m. The agent's full pipeline (perception included) is ``bench.agent``.

Data: the KITTI 07 and 09 minis (10 real frames each, ground truth from poses.txt) from ``URBANSG_DATA`` and
simulated routes of ``bench.odometry`` (raw sweeps simulated once and cached in ``URBANSG_BENCH_CACHE``).

    .venv/bin/python -m bench.odometry_peers [--quick] [--scenarios TEXT] [--threads 1] [--json FILE]
"""
from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from bench.odometry import CACHE, DATA, scenarios as sim_scenarios
from urbansg.core.agent_config import OdometryConfig, PreprocessConfig
from urbansg.evaluation.agent_run import endpoint_drift
from bench.odometry import max_position_error

RPE_MIN_DISTANCE_M = 200.0


@dataclass(frozen=True)
class Route:
    name: str
    points: list  # (N, 4) float32 per frame, lidar frame
    stamps: list
    gt: list  # 4x4 ground-truth T_world_lidar per frame


@dataclass(frozen=True)
class OdometryRun:
    frames: int
    wall_s: float
    cpu_s: float
    distance_m: float
    drift_percent: float
    max_error_m: float
    rpe_per_100m_percent: float | None

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.wall_s

    @property
    def cpu_ms_per_frame(self) -> float:
        return 1000.0 * self.cpu_s / self.frames


def kitti_routes() -> list[Route]:
    from urbansg.sources.kitti import KittiSequence

    out = []
    for seq in ("07", "09"):
        path = DATA / "kitti_mini" / seq
        if not path.exists():
            continue
        frames = list(KittiSequence(path))
        out.append(Route(f"KITTI {seq} (10 real frames)", [f.points for f in frames], [f.stamp for f in frames],
                         [f.gt_T_world_lidar for f in frames]))
    return out


def sim_route(scenario) -> Route:
    """Raw sweeps of a ``bench.odometry`` scenario, simulated once (no cameras) and cached."""
    sim_sources = b"".join((Path(__file__).parents[1] / "urbansg" / "sources" / "sim" / f).read_bytes()
                           for f in ("routes.py", "run.py", "lidar.py"))
    key = hashlib.sha1(f"raw|{scenario.spec}|{scenario.agent}".encode() + sim_sources).hexdigest()
    path = CACHE / f"raw-{key[:16]}.npz"
    if not path.exists():
        from urbansg.sources.spec import open_dataset

        points, stamps, gt = [], [], []
        for frame in open_dataset(scenario.spec, agent=scenario.agent, cameras=0):
            points.append(np.asarray(frame.points, np.float32))
            stamps.append(frame.stamp)
            gt.append(frame.gt_T_world_lidar)
        CACHE.mkdir(parents=True, exist_ok=True)
        np.savez(path, stamps=np.array(stamps), gt=np.array(gt), **{f"p{k}": p for k, p in enumerate(points)})
    z = np.load(path)
    n = len(z["stamps"])
    return Route(scenario.name, [z[f"p{k}"] for k in range(n)], list(z["stamps"]), list(z["gt"]))


def run_agent(route: Route, threads: int) -> tuple[list[np.ndarray], float, float]:
    """(poses, wall s, CPU s) of preprocessing + the agent's odometry."""
    from agent.odometry import LidarOdometry
    from agent.preprocess import preprocess

    pre = PreprocessConfig()
    odometry = LidarOdometry(OdometryConfig(num_threads=threads), pre.voxel_size_m)
    poses = []
    w0, c0 = time.perf_counter(), time.process_time()
    for points, stamp in zip(route.points, route.stamps):
        poses.append(odometry.update(preprocess(points, pre).voxels, stamp).T_odom_lidar)
    return poses, time.perf_counter() - w0, time.process_time() - c0


def run_kiss_icp(route: Route, threads: int) -> tuple[list[np.ndarray], float, float]:
    """(poses, wall s, CPU s) of kiss-icp on the raw points (x, y, z as float64, as its pipeline passes them)."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    config = KISSConfig()
    config.data.deskew = False
    config.registration.max_num_threads = threads
    config.mapping.voxel_size = config.data.max_range / 100.0  # what kiss_icp.config.load_config fills in
    odometry = KissICP(config)
    poses, no_times = [], np.zeros(0)
    w0, c0 = time.perf_counter(), time.process_time()
    for points in route.points:
        odometry.register_frame(np.ascontiguousarray(points[:, :3], dtype=np.float64), no_times)
        poses.append(np.array(odometry.last_pose))
    return poses, time.perf_counter() - w0, time.process_time() - c0


def rpe_per_100m(poses: list[np.ndarray], gt: list[np.ndarray]) -> float:
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=100, delta_unit=metrics.Unit.meters, all_pairs=False)
    rpe.process_data((PosePath3D(poses_se3=[np.linalg.inv(gt[0]) @ T for T in gt]),
                      PosePath3D(poses_se3=[np.linalg.inv(poses[0]) @ T for T in poses])))
    return float(rpe.get_statistic(metrics.StatisticsType.mean))  # metres per 100 m = %


def score(route: Route, poses: list[np.ndarray], wall: float, cpu: float) -> OdometryRun:
    drift = endpoint_drift(poses, route.gt)
    rpe = rpe_per_100m(poses, route.gt) if drift.distance_m >= RPE_MIN_DISTANCE_M else None
    return OdometryRun(len(poses), wall, cpu, drift.distance_m, drift.percent, max_position_error(poses, route.gt), rpe)


def compare(route: Route, threads: int, repeats: int) -> dict[str, OdometryRun]:
    """Both odometries ``repeats`` times, interleaved (a load change on the shared machine hits both); the run
    with the median wall time of each is kept (the poses are the same in every repeat)."""
    runs: dict[str, list] = {"agent": [], "kiss-icp": []}
    for _ in range(repeats):
        runs["agent"].append(run_agent(route, threads))
        runs["kiss-icp"].append(run_kiss_icp(route, threads))
    return {name: score(route, *sorted(r, key=lambda x: x[1])[len(r) // 2]) for name, r in runs.items()}


def summary(results: dict[str, dict[str, OdometryRun]]) -> dict:
    """Medians over routes of the per-route ratios agent / kiss-icp (frames/s, CPU) and of the drifts."""
    speed = [r["agent"].frames_per_s / r["kiss-icp"].frames_per_s for r in results.values()]
    cpu = [r["kiss-icp"].cpu_ms_per_frame / r["agent"].cpu_ms_per_frame for r in results.values()]
    sim = {k: r for k, r in results.items() if not k.startswith("KITTI")}
    return {"routes": len(results), "median_frames_per_s_ratio": float(np.median(speed)),
            "median_cpu_ratio_kiss_over_agent": float(np.median(cpu)),
            "agent_faster_on": sum(s > 1 for s in speed),
            "agent_drift_not_worse_on": sum(r["agent"].drift_percent <= r["kiss-icp"].drift_percent for r in results.values()),
            "median_drift_percent": {k: float(np.median([r[k].drift_percent for r in sim.values()])) if sim else None
                                     for k in ("agent", "kiss-icp")}}


def _row(name: str, r: dict[str, OdometryRun]) -> str:
    a, k = r["agent"], r["kiss-icp"]

    def cell(x: OdometryRun) -> str:
        rpe = f"{x.rpe_per_100m_percent:5.2f}" if x.rpe_per_100m_percent is not None else "    -"
        return (f"{x.frames_per_s:6.1f} f/s {x.cpu_ms_per_frame:6.1f} ms  {x.drift_percent:6.2f} %  "
                f"max {x.max_error_m:6.2f} m  rpe {rpe}")
    return (f"{name:<28}{a.distance_m:6.0f} m | agent {cell(a)} | kiss-icp {cell(k)} | "
            f"speed x{a.frames_per_s / k.frames_per_s:4.2f}")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="KITTI minis and the demo's procedural routes only")
    parser.add_argument("--scenarios", help="only routes whose name contains this text")
    parser.add_argument("--threads", type=int, default=OdometryConfig().num_threads,
                        help="registration threads for both (default: the agent's)")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each odometry per route (median wall kept)")
    parser.add_argument("--json", type=Path, help="also write the figures to this file")
    args = parser.parse_args(argv)
    if importlib.util.find_spec("kiss_icp") is None:
        raise SystemExit("bench.odometry_peers needs kiss-icp: .venv/bin/pip install -c constraints.txt kiss-icp")
    todo = [s for s in sim_scenarios() if "sharp" not in s.name and (s.quick or not args.quick)
            and (not args.quick or s.name.startswith("procedural s14"))]
    load0 = os.getloadavg()
    results: dict[str, dict[str, OdometryRun]] = {}
    print(f"odometry vs kiss-icp, {args.threads} registration thread(s) each, load {load0[0]:.1f}", flush=True)
    for route in kitti_routes() + [sim_route(s) for s in todo
                                   if not args.scenarios or args.scenarios in s.name]:
        if args.scenarios and args.scenarios not in route.name:
            continue
        results[route.name] = compare(route, args.threads, args.repeats)
        print(_row(route.name, results[route.name]), flush=True)
    s = summary(results)
    print(f"\nmedian over {s['routes']} routes: agent / kiss-icp frames/s x{s['median_frames_per_s_ratio']:.2f} "
          f"(target >= 1.5), CPU kiss-icp / agent x{s['median_cpu_ratio_kiss_over_agent']:.2f}; agent faster on "
          f"{s['agent_faster_on']}, drift not worse on {s['agent_drift_not_worse_on']}; simulated routes' median "
          f"drift agent {s['median_drift_percent']['agent']} % vs kiss-icp {s['median_drift_percent']['kiss-icp']} %; "
          f"load {load0[0]:.1f} -> {os.getloadavg()[0]:.1f}")
    out = {"threads": args.threads, "repeats": args.repeats, "load_average": [load0[0], os.getloadavg()[0]], "summary": s,
           "routes": {k: {n: asdict(r) | {"frames_per_s": r.frames_per_s, "cpu_ms_per_frame": r.cpu_ms_per_frame}
                          for n, r in v.items()} for k, v in results.items()}}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
