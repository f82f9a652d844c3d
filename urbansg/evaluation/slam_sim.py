"""Keyframes for the SLAM worker made from the simulator, as the agent pipeline will send them.

Each agent gets a keyframe every ``spacing`` metres of travel: the simulated LiDAR sweep (sensor frame,
voxel-downsampled, range-cut) and an odometry pose made from ground truth with seeded drift
(per-step translation/yaw noise and a scale bias), expressed in an arbitrary per-agent odometry
frame (shifted by hundreds of metres and rotated), so nothing can rely on the agents' offsets.
For tests, the evaluation and the benchmark; agents themselves never see ground truth.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from urbansg.core.records import KeyframeRecord
from urbansg.core.geometry import pose_from_xy_yaw

# The REFERENCE shifts of agents 2 and 3, plus a yaw each; agent 0 is rotated too.
DEFAULT_OFFSETS = ((0.0, 0.0, 0.7), (500.0, 200.0, -2.1), (1000.0, 400.0, 2.8))


@dataclass(frozen=True)
class SimKeyframes:
    records: tuple[KeyframeRecord, ...]  # all agents, in stamp order (the arrival order to write them in)
    gt_T_world_keyframe: dict[tuple[str, int], np.ndarray]
    T_odom_world: dict[str, np.ndarray]  # the injected offsets (ground truth, for tests)


@dataclass(frozen=True)
class DriftModel:
    sigma_t_frac: float = 0.01  # translation noise per step, fraction of the step length
    sigma_yaw: float = 0.002  # rad per step
    sigma_tilt: float = 0.0005  # roll/pitch noise per step (rad)
    scale_bias: float = 0.005  # odometry over-estimates distance by this fraction


def _small_rotation(rng: np.random.Generator, drift: DriftModel) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    rv = np.array([rng.normal(0, drift.sigma_tilt), rng.normal(0, drift.sigma_tilt), rng.normal(0, drift.sigma_yaw)])
    return Rotation.from_rotvec(rv).as_matrix()


def drifted_odometry(gt: list[np.ndarray], rng: np.random.Generator, drift: DriftModel = DriftModel()) -> list[np.ndarray]:
    """T_driftworld_keyframe per keyframe: ground-truth steps with noise, chained from the first pose."""
    out = [gt[0].copy()]
    for a, b in zip(gt[:-1], gt[1:]):
        step = np.linalg.inv(a) @ b
        noisy = step.copy()
        length = float(np.linalg.norm(step[:3, 3]))
        noisy[:3, 3] = step[:3, 3] * (1 + drift.scale_bias) + rng.normal(0, drift.sigma_t_frac * length + 1e-4, 3)
        noisy[:3, :3] = step[:3, :3] @ _small_rotation(rng, drift)
        out.append(out[-1] @ noisy)
    return out


def voxel_downsample(points: np.ndarray, labels: np.ndarray | None, voxel: float) -> tuple[np.ndarray, np.ndarray | None]:
    cells = np.floor(points[:, :3] / voxel).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    first.sort()
    return points[first], None if labels is None else labels[first]


def keyframe_record(agent_id: str, seq: int, stamp: float, T_odom: np.ndarray, points: np.ndarray,
                    labels: np.ndarray | None) -> KeyframeRecord:
    scan = np.ascontiguousarray(points, dtype="<f4").tobytes()
    lab = None if labels is None else np.ascontiguousarray(labels, dtype="<u4").tobytes()
    digest = hashlib.sha256(f"{agent_id}/{seq}".encode() + scan + (lab or b"")).hexdigest()
    return KeyframeRecord(agent_id, seq, stamp, T_odom, len(points), scan, lab, digest)


def simulate_keyframes(spec: str = "sim:procedural?seed=3", agents: int = 3, spacing: float = 4.0,
                       max_keyframes: int | tuple[int, ...] = 60, voxel: float = 0.4, max_range: float = 70.0,
                       azimuth_steps: int = 900, seed: int = 0, offsets=DEFAULT_OFFSETS,
                       drift: DriftModel = DriftModel(), start_keyframe: int | tuple[int, ...] = 0,
                       route_nodes: tuple[tuple, ...] | None = None, frames: int = 1) -> SimKeyframes:
    """Keyframes of ``agents`` simulated agents (``max_keyframes`` / ``start_keyframe`` per agent or for all).

    ``route_nodes``: explicit routes instead of the planned ones, one road-graph node path per agent (agent i
    drives path i in the driving-side lane, starting ``stagger`` seconds after agent i - 1), e.g. one street
    in opposite directions. ``frames``: the simulation's length in LiDAR frames (10 Hz), which sets how long
    routes=showcase plans its routes (the keyframes themselves follow ``max_keyframes``)."""
    from urbansg.sources.spec import build_simulation
    from urbansg.sources.sim.lidar import Lidar, LidarModel

    sim = build_simulation(spec, agents=agents, frames=frames, cameras=0)
    if route_nodes is not None:
        from urbansg.sources.sim.routes import GraphRoute

        if len(route_nodes) != agents:
            raise ValueError(f"route_nodes: {len(route_nodes)} paths for {agents} agents")
        sim.routes = [GraphRoute.from_nodes(sim.world.graph, list(nodes), sim.world.layout.drive_side,
                                            sim.config.speed, i * sim.config.stagger_s, sim.config.corner_accel)
                      for i, nodes in enumerate(route_nodes)]
    lidar = Lidar(sim.caster, LidarModel(azimuth_steps=azimuth_steps))
    limits = max_keyframes if isinstance(max_keyframes, tuple) else (max_keyframes,) * agents
    starts = start_keyframe if isinstance(start_keyframe, tuple) else (start_keyframe,) * agents
    records, gt_all, offsets_out = [], {}, {}
    for i in range(agents):
        route, agent_id = sim.routes[i], sim.agent_id(i)
        arcs = np.arange(starts[i], starts[i] + limits[i]) * spacing  # a keyframe every `spacing` metres
        if hasattr(route, "time_at"):  # planned routes slow down for corners
            stamps = np.array([route.time_at(s) for s in arcs if s <= route.lane.length])
        else:
            stamps = route.t_start + arcs / sim.config.speed
            stamps = stamps[stamps <= route.t_start + route.duration]
        gt = [sim.gt_T_world_lidar(i, float(t)) for t in stamps]
        rng = np.random.default_rng([seed, i, 99])
        ox, oy, oyaw = offsets[i % len(offsets)]
        T_odom_world = pose_from_xy_yaw(ox, oy, oyaw)
        offsets_out[agent_id] = T_odom_world
        odom = drifted_odometry(gt, rng, drift)
        for k, (t, T_gt, T_o) in enumerate(zip(stamps, gt, odom)):
            sweep = lidar.sweep(T_gt, float(t), np.random.default_rng([seed, i, k, 5]))
            pts, lab = sweep.points, sweep.labels
            keep = np.linalg.norm(pts[:, :3], axis=1) <= max_range
            pts, lab = voxel_downsample(pts[keep], None if lab is None else lab[keep], voxel)
            records.append(keyframe_record(agent_id, k, float(t), T_odom_world @ T_o, pts, lab))
            gt_all[(agent_id, k)] = T_gt
    records.sort(key=lambda r: (r.stamp, r.agent_id))
    return SimKeyframes(tuple(records), gt_all, offsets_out)


def write_keyframes(store, records) -> None:
    """Register the agents and store the keyframes in the given order (which becomes the arrival order)."""
    for agent in sorted({r.agent_id for r in records}):
        store.register_agent(agent)
    for start in range(0, len(records), 64):
        store.write_ingest(list(records[start:start + 64]))


def lagged_order(records, seed: int, max_lag_s: float) -> list:
    """Keyframe records in another arrival order: each agent's delayed by its own random lag (0 .. ``max_lag_s``
    seconds, seeded), so each agent's own order is kept and only the interleaving of the agents changes (agents
    upload over links of different delay). Works on anything with ``agent_id``, ``seq`` and ``stamp``."""
    rng = np.random.default_rng(seed)
    lag = {a: float(rng.uniform(0.0, max_lag_s)) for a in sorted({r.agent_id for r in records})}
    return sorted(records, key=lambda r: (r.stamp + lag[r.agent_id], r.agent_id, r.seq))
