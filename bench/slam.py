"""SLAM worker benchmark: time per keyframe with 5k, 20k and 50k keyframes in the graph.

    .venv/bin/python -m bench.slam [--sizes 5000,20000,50000]

Parts: Scan Context (descriptor + ring-key search + FFT column-shift distances, synthetic descriptors
in the database), scan preparation and one GICP verification (real simulated scans), optimisation
(ISAM2 update of a synthetic 3-agent graph of that size; a loop-closing update; reading all poses
for a revision). Alternatives measured in the same run: faiss vs scipy cKDTree vs numpy ring-key
search, ISAM2 vs batch LM. Per-keyframe totals use the verification rate measured by urbansg.evaluation.slam_run.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from slam import scancontext as sc
from slam.candidates import ScanContextIndex
from urbansg.core.slam_config import SlamConfig
from slam.posegraph import PoseGraph
from urbansg.core.geometry import pose_from_xy_yaw


def _stats(samples) -> tuple[float, float]:
    a = np.asarray(samples) * 1e3
    return float(np.median(a)), float(np.percentile(a, 95))


def _timed(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def synthetic_descriptor(rng) -> np.ndarray:
    occupancy = rng.uniform(0.2, 0.95, (20, 1))
    return np.where(rng.random((20, 60)) < occupancy, rng.uniform(0.5, 12, (20, 60)), 0.0).astype(np.float32)


def bench_scancontext(n: int, rng) -> dict:
    from scipy.spatial import cKDTree

    index = ScanContextIndex()
    descs = [synthetic_descriptor(rng) for _ in range(n)]
    for key, d in enumerate(descs):
        index.add(key, d)
    queries = [synthetic_descriptor(rng) for _ in range(200)]
    it = iter(range(10**9))
    full = _timed(lambda: index.query(queries[next(it) % 200], 10, set(range(10))), 200)
    rk = np.stack([sc.ring_key(d) for d in descs])
    tree = cKDTree(rk)
    qk = [sc.ring_key(q) for q in queries]
    faiss_t = _timed(lambda: index.ring_key_neighbours(qk[next(it) % 200], 20), 200)
    kd_t = _timed(lambda: tree.query(qk[next(it) % 200], 20), 200)
    t0 = time.perf_counter()
    cKDTree(rk)
    rebuild = time.perf_counter() - t0
    np_t = _timed(lambda: np.argpartition(((rk - qk[next(it) % 200]) ** 2).sum(1), 20)[:20], 50)
    return {"query": _stats(full), "faiss": _stats(faiss_t), "ckdtree": _stats(kd_t), "numpy": _stats(np_t),
            "ckdtree_rebuild_ms": rebuild * 1e3}


def synthetic_graph(n: int, rng, config: SlamConfig) -> tuple[PoseGraph, list[int]]:
    """Three agents' chains (2 m steps, gentle turns) joined into one map, a loop edge every 50 keyframes to a
    keyframe 30-600 arrivals back (places revisited across agents; city loops are local, not graph-wide)."""
    graph = PoseGraph(config)
    last = {}
    truth = {}
    for key in range(n):
        agent = key % 3
        if agent not in last:
            T = pose_from_xy_yaw(100.0 * agent, 0.0, 0.5 * agent)
            graph.add_pose(key, T)
            if agent == 0:
                graph.add_prior(key, T)
        else:
            step = pose_from_xy_yaw(2.0, 0.0, rng.normal(0, 0.02))
            T = truth[last[agent]] @ step
            graph.add_pose(key, T)
            graph.add_between("odometry", last[agent], key, step)
        truth[key] = T
        last[agent] = key
        if key >= 3 and (key % 50 == 0 or key < 3 * 3):
            other = max(0, key - int(rng.integers(30, 600)))
            if key < 9:  # join the three chains early on
                other = key % 3 and key - (key % 3)
            graph.add_between("loop", other, key, np.linalg.inv(truth[other]) @ T)
    t0 = time.perf_counter()
    graph.rebuild()
    return graph, [time.perf_counter() - t0, last, truth]


def bench_optimisation(n: int, rng, config: SlamConfig) -> dict:
    graph, (batch_s, last, truth) = synthetic_graph(n, rng, config)
    key = n
    samples, loop_samples = [], []

    def add(loop: bool):
        nonlocal key
        agent = key % 3
        step = pose_from_xy_yaw(2.0, 0.0, rng.normal(0, 0.02))
        T = truth[last[agent]] @ step
        truth[key] = T
        t0 = time.perf_counter()
        graph.add_pose(key, T)
        graph.add_between("odometry", last[agent], key, step)
        graph.update()
        if loop:
            other = key - int(rng.integers(30, 600))
            graph.add_between("loop", other, key, np.linalg.inv(truth[other]) @ T)
            graph.update(config.isam_extra_updates)
        (loop_samples if loop else samples).append(time.perf_counter() - t0)
        last[agent] = key
        key += 1

    for i in range(150):
        add(loop=(i % 30 == 29))
    read = _timed(lambda: (graph._isam.update(), setattr(graph, "_dirty", True), graph.poses()), 3)
    return {"isam2": _stats(samples), "isam2_loop": _stats(loop_samples), "read_all_poses": _stats(read),
            "batch_lm_ms": batch_s * 1e3}


def bench_verification(config: SlamConfig) -> dict:
    from urbansg.evaluation.slam_sim import simulate_keyframes
    from slam.verification import prepare_for_matching, verify_loop

    sim = simulate_keyframes("sim:procedural?seed=3", agents=2, spacing=4.0, max_keyframes=(3, 3),
                             start_keyframe=(44, 23), azimuth_steps=2170, voxel=0.2, seed=1)
    recs = sim.records
    pts = [r.points() for r in recs]
    labels = [np.frombuffer(r.scan_labels, dtype="<u4") for r in recs]
    describe = _timed(lambda: sc.descriptor(pts[0]), 20)
    prepared = [prepare_for_matching(p, l, config) for p, l in zip(pts, labels)]
    prep = _timed(lambda: prepare_for_matching(pts[0], labels[0], config), 10)
    pairs = [(a, b) for a in range(len(recs)) for b in range(len(recs)) if recs[a].agent_id != recs[b].agent_id]
    it = iter(range(10**9))
    ver = _timed(lambda: verify_loop(*(prepared[i] for i in pairs[next(it) % len(pairs)]), np.eye(4), config), 12)
    return {"points": int(np.mean([len(p) for p in pts])), "descriptor": _stats(describe), "prepare": _stats(prep),
            "verify": _stats(ver)}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="5000,20000,50000")
    parser.add_argument("--verify-rate", type=float, default=0.23,
                        help="GICP verifications per keyframe (measured by urbansg.evaluation.slam_run)")
    parser.add_argument("--loop-rate", type=float, default=0.05, help="accepted loop edges per keyframe")
    args = parser.parse_args(argv)
    config = SlamConfig()
    rng = np.random.default_rng(0)
    v = bench_verification(config)
    print(f"scan ({v['points']} pts): descriptor {v['descriptor'][0]:.2f} ms, prepare {v['prepare'][0]:.1f} ms, "
          f"verification median {v['verify'][0]:.1f} / p95 {v['verify'][1]:.1f} ms", flush=True)
    out = {"verification": v, "sizes": {}, "target_keyframes_per_s_at_20k": 15}
    print("| keyframes | SC query med/p95 | faiss / cKDTree / numpy ring-key (med) | ISAM2 med/p95 | loop update med | "
          "read poses | batch LM | est. per keyframe | keyframes/s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n in [int(s) for s in args.sizes.split(",")]:
        s = bench_scancontext(n, rng)
        try:
            o = bench_optimisation(n, rng, config)
        except RuntimeError as exc:  # GTSAM IndeterminantLinearSystem: reported, see docs/BENCHMARKS.md
            print(f"| {n:,} | {s['query'][0]:.2f} / {s['query'][1]:.2f} ms | faiss {s['faiss'][0]:.3f} / cKDTree "
                  f"{s['ckdtree'][0]:.3f} ms | optimisation failed: {str(exc).strip().splitlines()[0]} |", flush=True)
            out["sizes"][n] = {"scancontext": s, "optimisation_failed": str(exc).strip().splitlines()[0]}
            continue
        # scans are prepared lazily: only the (at most two) keyframes of a verification need it
        per_kf = (v["descriptor"][0] + s["query"][0] + args.verify_rate * (v["verify"][0] + 2 * v["prepare"][0])
                  + o["isam2"][0] + args.loop_rate * o["isam2_loop"][0] + o["read_all_poses"][0] / config.batch_keyframes)
        print(f"| {n:,} | {s['query'][0]:.2f} / {s['query'][1]:.2f} ms | {s['faiss'][0]:.3f} / {s['ckdtree'][0]:.3f} / "
              f"{s['numpy'][0]:.3f} ms (cKDTree rebuild {s['ckdtree_rebuild_ms']:.0f} ms) | "
              f"{o['isam2'][0]:.2f} / {o['isam2'][1]:.2f} ms | {o['isam2_loop'][0]:.1f} ms | {o['read_all_poses'][0]:.0f} ms | "
              f"{o['batch_lm_ms']:.0f} ms ({o['batch_lm_ms'] / max(o['isam2'][0], 1e-6):.0f}x ISAM2) | {per_kf:.1f} ms | "
              f"{1e3 / per_kf:.0f} |", flush=True)
        out["sizes"][n] = {"scancontext": s, "optimisation": o, "per_keyframe_ms": per_kf, "keyframes_per_s": 1e3 / per_kf,
                           "ratio_faiss_vs_ckdtree": s["ckdtree"][0] / max(s["faiss"][0], 1e-9)}
    costs = {n: r["per_keyframe_ms"] for n, r in out["sizes"].items() if "per_keyframe_ms" in r}
    if len(costs) > 1:
        base = min(costs)
        out["per_keyframe_ratio_to_smallest"] = {n: c / costs[base] for n, c in costs.items()}
        print(f"per-keyframe cost as a ratio to {base:,} keyframes (flat: <= 1.5x at the largest): " + ", ".join(
            f"{n:,}: x{c / costs[base]:.2f}" for n, c in costs.items()), flush=True)
    return out


if __name__ == "__main__":
    main()
