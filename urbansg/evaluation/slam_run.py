"""Evaluation on simulated runs of 1, 2 and 3 agents over overlapping routes (results in docs/SLAM.md).

    .venv/bin/python -m urbansg.evaluation.slam_run [--keyframes 250] [--spacing 4] [--seed 3]

Per run: ATE (m, all agents jointly, rigid alignment), KITTI-style relative errors (%, deg/km; mean over
agents, segments 100-400 m), odometry-only errors for comparison, loop edges accepted (inter/intra-agent)
and how many are wrong (> 1 m or 3 deg from ground truth), and the time from the first overlap of two
agents (their keyframes within 10 m by ground truth) to their maps joining.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from urbansg.core.slam_config import SlamConfig
from slam.engine import SlamEngine
from slam.metrics import ate_rmse, kitti_relative_error
from urbansg.evaluation.slam_sim import SimKeyframes, simulate_keyframes
from urbansg.core.geometry import inverse, pose_error


def _labels(r):
    return None if r.scan_labels is None else np.frombuffer(r.scan_labels, dtype="<u4")


def _edge_error(sim: SimKeyframes, e) -> tuple[float, float]:
    gt = sim.gt_T_world_keyframe
    T_true = inverse(gt[(e.target_agent, e.target_seq)]) @ gt[(e.source_agent, e.source_seq)]
    t_err, r_err = pose_error(T_true, e.T_target_source)
    return t_err, float(np.degrees(r_err))


def _first_overlap(sim: SimKeyframes, records) -> float | None:
    """Stamp of the first keyframe that lies within 10 m of an earlier keyframe of another agent."""
    seen = []
    for r in records:
        p = sim.gt_T_world_keyframe[(r.agent_id, r.seq)][:3, 3]
        if any(a != r.agent_id and np.linalg.norm(p - q) < 10 for a, q in seen):
            return r.stamp
        seen.append((r.agent_id, p))
    return None


def run(sim: SimKeyframes, agents: list[str], config: SlamConfig = SlamConfig()) -> dict:
    records = [r for r in sim.records if r.agent_id in agents]
    stamp = {(r.agent_id, r.seq): r.stamp for r in records}
    engine = SlamEngine(config)
    t0 = time.perf_counter()
    join_stamp = None
    for arrival, r in enumerate(records, start=1):
        pts, lab = r.points(), _labels(r)
        edges = engine.add_keyframe(r.agent_id, r.seq, arrival, r.T_odom_keyframe, engine.describe(pts, lab),
                                    engine.prepare(pts, lab))
        if join_stamp is None and any(e.joined for e in edges):
            join_stamp = r.stamp
    elapsed = time.perf_counter() - t0
    keys, T = engine.poses()
    gt = np.array([sim.gt_T_world_keyframe[engine.nodes[k]] for k in keys])
    rel, odo_rel = [], []
    for agent in agents:
        idx = [i for i, k in enumerate(keys) if engine.nodes[k][0] == agent]
        rel.append(kitti_relative_error(list(T[idx]), list(gt[idx])))
        odo = [engine.T_odom[keys[i]] for i in idx]
        odo_rel.append(kitti_relative_error(odo, list(gt[idx])))
    odo_xyz = []  # odometry-only: each agent aligned on its own (the best odometry can do, offsets unknown)
    odo_ate = [ate_rmse(np.array([engine.T_odom[keys[i]][:3, 3] for i in range(len(keys)) if engine.nodes[keys[i]][0] == a]),
                        np.array([gt[i][:3, 3] for i in range(len(keys)) if engine.nodes[keys[i]][0] == a])) for a in agents]
    errors = [(_edge_error(sim, e), e) for e in engine.loop_edges]
    wrong = [e for (t, r), e in errors if t > 1.0 or r > 3.0]
    inter = [e for e in engine.loop_edges if e.target_agent != e.source_agent]
    overlap = _first_overlap(sim, records)
    return {
        "agents": len(agents), "keyframes": len(records),
        "ate_m": round(ate_rmse(T[:, :3, 3], gt[:, :3, 3]), 2),
        "rel_translation_pct": round(float(np.nanmean([r.translation_pct for r in rel])), 2),
        "rel_rotation_deg_per_km": round(float(np.nanmean([r.rotation_deg_per_km for r in rel])), 2),
        "odometry_ate_m_per_agent_aligned": round(float(np.mean(odo_ate)), 2),
        "odometry_rel_translation_pct": round(float(np.nanmean([r.translation_pct for r in odo_rel])), 2),
        "odometry_rel_rotation_deg_per_km": round(float(np.nanmean([r.rotation_deg_per_km for r in odo_rel])), 2),
        "loops_inter_agent": len(inter), "loops_intra_agent": len(engine.loop_edges) - len(inter),
        "loops_wrong": len(wrong), "verifications": engine.verifications, "maps": len(set(engine.maps.snapshot().values())),
        "first_overlap_to_join_s": None if overlap is None or join_stamp is None else round(join_stamp - overlap, 2),
        "worker_ms_per_keyframe": round(1e3 * elapsed / len(records), 1), "timings_ms": engine.timings.as_ms(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keyframes", type=int, default=250, help="keyframes per agent at most")
    parser.add_argument("--spacing", type=float, default=4.0, help="metres between keyframes")
    parser.add_argument("--seed", type=int, default=3, help="procedural world seed")
    args = parser.parse_args()
    t0 = time.perf_counter()
    sim = simulate_keyframes(f"sim:procedural?seed={args.seed}", agents=3, spacing=args.spacing,
                             max_keyframes=args.keyframes, seed=1)
    print(f"simulated {len(sim.records)} keyframes in {time.perf_counter() - t0:.0f} s", flush=True)
    agents = sorted({r.agent_id for r in sim.records})
    for n in (1, 2, 3):
        print(json.dumps(run(sim, agents[:n])), flush=True)


if __name__ == "__main__":
    main()
