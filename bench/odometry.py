"""Odometry robustness: drift of the agent's LiDAR odometry on the simulated routes that broke it.

Every scenario is a route of the demo or the evaluation (procedural city of seed 14 at 8 and 12 m/s, other
procedural seeds, the Oxford meeting routes, a 1 km Oxford route). Each odometry variant (the current
defaults, fixed registration grids, the previous single-grid odometry) runs over the same preprocessed
sweeps; the table gives the end-point drift in % of the distance, the largest position error along the
route (after aligning the first pose) and the failed frames. A route counts as *diverged* when its
drift exceeds ``--diverged-percent`` (5 %). CPU time per frame is given as a ratio to the defaults.

Sweeps are simulated once (no cameras) and their 0.2 m voxels cached in ``URBANSG_BENCH_CACHE``
(default ``~/.cache/urbansg/odometry``, keyed by the spec and the simulator's route/LiDAR sources), so
variants and re-runs cost only the odometry.

    .venv/bin/python -m bench.odometry [--quick] [--variants default,grid0.3,previous] [--scenarios oxford]
"""
from __future__ import annotations

import argparse
import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from urbansg.core.agent_config import OdometryConfig, PreprocessConfig
from urbansg.evaluation.agent_run import endpoint_drift
from agent.odometry import LidarOdometry
from agent.preprocess import preprocess
from urbansg.core.geometry import inverse

DATA = Path(os.environ.get("URBANSG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
OXFORD_OSM = DATA / "osm" / "oxford_2015.osm"
CACHE = Path(os.environ.get("URBANSG_BENCH_CACHE", Path.home() / ".cache" / "urbansg" / "odometry"))


@dataclass(frozen=True)
class Scenario:
    name: str
    spec: str
    agent: int
    quick: bool = True  # part of --quick


def scenarios() -> list[Scenario]:
    demo = "sim:procedural?blocks=3&seed={seed}&agents=3&frames=250&speed={speed}"
    oxford = f"sim:osm:{OXFORD_OSM}?seed={{seed}}&agents=3&frames=250&speed=8"
    out = [Scenario(f"procedural s14 a{i} 8m/s", demo.format(seed=14, speed=8), i) for i in range(3)]
    # stress: no slowing down for corners (as the simulator drove before its speed profile; 90 degrees in ~5 m
    # at full speed: 13 m/s^2 at 8 m/s, the yaw rate jumps to 150 degrees/s within a frame - no car does this)
    sharp = "&corner_accel=1000"
    out += [Scenario(f"procedural s14 a{i} 8m/s sharp", demo.format(seed=14, speed=8) + sharp, i) for i in range(3)]
    out += [Scenario("procedural s14 a0 12m/s sharp", demo.format(seed=14, speed=12) + sharp, 0)]
    out += [Scenario("procedural s14 a0 12m/s", demo.format(seed=14, speed=12), 0),
            Scenario("procedural s18 a0 8m/s", demo.format(seed=18, speed=8), 0, quick=False),
            Scenario("procedural s20 a0 8m/s", demo.format(seed=20, speed=8), 0, quick=False)]
    if OXFORD_OSM.exists():
        out += [Scenario(f"oxford s14 a{i} 8m/s", oxford.format(seed=14), i) for i in range(3)]
        out += [Scenario(f"oxford s1 a{i} 8m/s", oxford.format(seed=1), i, quick=False) for i in range(3)]
        out += [Scenario("oxford s1 1km 8m/s", f"sim:osm:{OXFORD_OSM}?seed=1&agents=1&frames=1250&speed=8", 0,
                         quick=False)]
    return out


def variants() -> dict[str, OdometryConfig]:
    """The defaults, the defaults on a finer registration grid, and the odometry before its robustness work
    (no wide retry, no degeneracy handling, 20 neighbours for covariances) on both grids."""
    previous = {"wide_correspondence_m": 0.0, "degenerate_eigenvalue": 0.0, "num_neighbors": 20}
    return {"default": OdometryConfig(), "grid0.3": OdometryConfig(voxel_size_m=0.3),
            "previous": OdometryConfig(**previous), "previous0.3": OdometryConfig(voxel_size_m=0.3, **previous)}


def sweeps(scenario: Scenario, preprocess_config: PreprocessConfig) -> tuple[list[np.ndarray], list[float], list]:
    """(0.2 m voxels per sweep, stamps, ground-truth poses), simulated once and cached."""
    sim_sources = b"".join((Path(__file__).parents[1] / "urbansg" / "sources" / "sim" / f).read_bytes() for f in ("routes.py", "run.py", "lidar.py"))
    key = hashlib.sha1(f"{scenario.spec}|{scenario.agent}|{preprocess_config.model_dump_json()}".encode()
                       + sim_sources).hexdigest()
    path = CACHE / f"{key[:16]}.npz"
    if path.exists():
        z = np.load(path)
        return [z[f"v{k}"] for k in range(len(z["stamps"]))], list(z["stamps"]), list(z["gt"])
    from urbansg.sources.spec import open_dataset

    voxels, stamps, gt = [], [], []
    source = open_dataset(scenario.spec, agent=scenario.agent, cameras=0)
    for frame in source:
        voxels.append(preprocess(frame.points, preprocess_config).voxels)
        stamps.append(frame.stamp)
        gt.append(frame.gt_T_world_lidar)
    CACHE.mkdir(parents=True, exist_ok=True)
    np.savez(path, stamps=np.array(stamps), gt=np.array(gt), **{f"v{k}": v for k, v in enumerate(voxels)})
    return voxels, stamps, gt


def run_odometry(config: OdometryConfig, voxels, stamps, voxel_size: float) -> tuple[list[np.ndarray], int, float]:
    """(poses, failed frames, process CPU seconds)."""
    odometry = LidarOdometry(config, voxel_size)
    poses, failures = [], 0
    t0 = time.process_time()
    for v, stamp in zip(voxels, stamps):
        result = odometry.update(v, stamp)
        poses.append(result.T_odom_lidar)
        failures += not result.ok
    return poses, failures, time.process_time() - t0


def max_position_error(poses: list[np.ndarray], gt: list[np.ndarray]) -> float:
    est = [inverse(poses[0]) @ T for T in poses]
    ref = [inverse(gt[0]) @ T for T in gt]
    return float(max(np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(est, ref)))


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="only the demo's routes (no extra seeds, no 1 km)")
    parser.add_argument("--variants", help="comma-separated subset of " + ",".join(variants()))
    parser.add_argument("--scenarios", help="only scenarios whose name contains this text")
    parser.add_argument("--diverged-percent", type=float, default=5.0)
    args = parser.parse_args(argv)
    chosen = {k: v for k, v in variants().items() if not args.variants or k in args.variants.split(",")}
    todo = [s for s in scenarios() if (s.quick or not args.quick) and (not args.scenarios or args.scenarios in s.name)]
    pre = PreprocessConfig()
    results: dict = {}
    for scenario in todo:
        voxels, stamps, gt = sweeps(scenario, pre)
        row = results[scenario.name] = {}
        for name, config in chosen.items():
            poses, failures, cpu = run_odometry(config, voxels, stamps, pre.voxel_size_m)
            drift = endpoint_drift(poses, gt)
            row[name] = {"distance_m": round(drift.distance_m, 1), "drift_percent": round(drift.percent, 2),
                         "max_error_m": round(max_position_error(poses, gt), 2), "failures": failures,
                         "cpu_ms_per_frame": round(1000 * cpu / len(voxels), 1)}
        print(_row(scenario.name, row), flush=True)
    summary = {name: {"diverged": sum(r[name]["drift_percent"] > args.diverged_percent for r in results.values()),
                      "worst_drift_percent": max(r[name]["drift_percent"] for r in results.values()),
                      "median_drift_percent": float(np.median([r[name]["drift_percent"] for r in results.values()])),
                      "cpu_ratio_to_default": _cpu_ratio(results, name)} for name in chosen}
    print(f"\n{'variant':<14}{'diverged':>10}{'worst %':>10}{'median %':>10}{'CPU vs default':>16}")
    for name, s in summary.items():
        print(f"{name:<14}{s['diverged']:>7}/{len(results):<2}{s['worst_drift_percent']:>10.2f}"
              f"{s['median_drift_percent']:>10.2f}{s['cpu_ratio_to_default']:>15.2f}x")
    return {"scenarios": results, "summary": summary, "diverged_percent": args.diverged_percent}


def _cpu_ratio(results: dict, name: str) -> float:
    if "default" not in next(iter(results.values()), {}):
        return float("nan")
    own = sum(r[name]["cpu_ms_per_frame"] for r in results.values())
    base = sum(r["default"]["cpu_ms_per_frame"] for r in results.values())
    return round(own / base, 2) if base else float("nan")


def _row(name: str, row: dict) -> str:
    cells = "  ".join(f"{v}: {r['drift_percent']:6.2f}% max {r['max_error_m']:6.2f} m f{r['failures']:<3}"
                      f" {r['cpu_ms_per_frame']:5.1f} ms" for v, r in row.items())
    dist = next(iter(row.values()))["distance_m"]
    return f"{name:<26}{dist:7.0f} m  {cells}"


if __name__ == "__main__":
    main()
