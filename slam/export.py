"""Export the optimised trajectories (TUM, one file per agent) and the pose graph (g2o, integer keys).

The g2o file is written here, not by gtsam.writeG2o (which drops the agent character of multi-agent
keys): vertices are the worker's node numbers (arrival order), with the agent and seq of each node
in a comment header. Loop edges carry the robust-kernel-free information of the configured sigmas.
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from urbansg.sources.tum import write_trajectory
from graph_store import report_reads, slam_tables
from urbansg.core.slam_config import SlamConfig
from urbansg.core.geometry import tq_from_matrix


def _tq_text(T: np.ndarray) -> str:
    t, (w, x, y, z) = tq_from_matrix(T)
    return " ".join(f"{v:.9f}" for v in (*t, x, y, z, w))


def _info_text(sigma_t: float, sigma_r: float) -> str:
    info = np.diag([1 / sigma_t**2] * 3 + [1 / sigma_r**2] * 3)  # g2o order: x y z, then rotation
    return " ".join(f"{info[i, j]:.6g}" for i in range(6) for j in range(i, 6))


def export_trajectories(store, out_dir: str | Path, config: SlamConfig = SlamConfig(), fmt: str = "tum") -> dict[str, Path]:
    """Write ``<agent>.tum`` (or ``<agent>.kitti`` + ``<agent>.times.txt``) per agent and ``pose_graph.g2o``;
    returns the written paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    poses = slam_tables.latest_keyframe_poses(store)
    nodes = slam_tables.consumed_keyframes(store)
    stamps = report_reads.keyframe_stamps(store)
    odom = {(k.agent_id, k.seq): k.T_odom_keyframe for k in _all_keyframes(store)}
    written: dict[str, Path] = {}
    per_agent = defaultdict(list)
    for n in nodes:
        if (n.agent_id, n.seq) in poses:
            per_agent[n.agent_id].append(n)
    for agent, agent_nodes in sorted(per_agent.items()):
        keys = [(n.agent_id, n.seq) for n in sorted(agent_nodes, key=lambda n: n.seq)]
        written[agent] = out / f"{agent}.{fmt}"
        write_trajectory(written[agent], np.array([stamps[k] for k in keys]), np.array([poses[k] for k in keys]), fmt)
    written["g2o"] = _write_g2o(out / "pose_graph.g2o", nodes, poses, odom, slam_tables.loop_edges(store), config)
    return written


def _all_keyframes(store):
    after = 0
    while True:
        batch = store.keyframes_after(after, limit=5000, with_scans=False)
        if not batch:
            return
        yield from batch
        after = batch[-1].arrival


def _write_g2o(path: Path, nodes, poses, odom, edges, config: SlamConfig) -> Path:
    key = {(n.agent_id, n.seq): n.node_key for n in nodes}
    lines = ["# urbansg pose graph, format 1: vertex ids are node keys (arrival order)"]
    lines += [f"# node {n.node_key} agent {n.agent_id} seq {n.seq}" for n in nodes]
    lines += [f"VERTEX_SE3:QUAT {n.node_key} {_tq_text(poses[(n.agent_id, n.seq)])}"
              for n in nodes if (n.agent_id, n.seq) in poses]
    odo_info = _info_text(config.odom_sigma_t, config.odom_sigma_r)
    last: dict[str, tuple[int, np.ndarray]] = {}
    for n in nodes:
        T = odom[(n.agent_id, n.seq)]
        if n.agent_id in last:
            k0, T0 = last[n.agent_id]
            lines.append(f"EDGE_SE3:QUAT {k0} {n.node_key} {_tq_text(np.linalg.inv(T0) @ T)} {odo_info}")
        last[n.agent_id] = (n.node_key, T)
    loop_info = _info_text(config.loop_sigma_t, config.loop_sigma_r)
    for e in edges:
        lines.append(f"EDGE_SE3:QUAT {key[(e.target_agent, e.target_seq)]} {key[(e.source_agent, e.source_seq)]} "
                     f"{_tq_text(e.T_target_source)} {loop_info}")
    path.write_text("\n".join(lines) + "\n")
    return path
