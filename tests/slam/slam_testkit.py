"""Helpers of the SLAM tests (not a test module)."""
from __future__ import annotations

import numpy as np

from urbansg.core.slam_config import SlamConfig
from slam.engine import SlamEngine
from slam.metrics import ate_rmse
from urbansg.core.geometry import inverse, pose_error


SUBSET = 120  # keyframes of the store and restart tests (the first map join happens within them)


def labels_of(record):
    return None if record.scan_labels is None else np.frombuffer(record.scan_labels, dtype="<u4")


def run_engine(sim, config: SlamConfig = SlamConfig(), engine_cls=SlamEngine, records=None):
    engine = engine_cls(config)
    for arrival, r in enumerate(records or sim.records, start=1):
        pts, lab = r.points(), labels_of(r)
        engine.add_keyframe(r.agent_id, r.seq, arrival, r.T_odom_keyframe, engine.describe(pts, lab),
                            engine.prepare(pts, lab))
    return engine


def edge_error(sim, edge) -> tuple[float, float]:
    """(translation m, rotation deg) error of a loop edge against ground truth."""
    T_gt = inverse(sim.gt_T_world_keyframe[(edge.target_agent, edge.target_seq)]) @ \
        sim.gt_T_world_keyframe[(edge.source_agent, edge.source_seq)]
    t_err, r_err = pose_error(T_gt, edge.T_target_source)
    return t_err, float(np.degrees(r_err))


def engine_ate(sim, engine, agents=None) -> float:
    keys, T = engine.poses()
    chosen = [i for i, k in enumerate(keys) if agents is None or engine.nodes[k][0] in agents]
    est = T[chosen][:, :3, 3]
    gt = np.array([sim.gt_T_world_keyframe[engine.nodes[keys[i]]][:3, 3] for i in chosen])
    return ate_rmse(est, gt)
