"""Three simulated agents with unknown offsets: maps join, loops are right, the robust kernel holds."""
from __future__ import annotations

import networkx as nx
import numpy as np

from graph_store import open_store, slam_tables
from graph_store.migrate import upgrade_to_head
from urbansg.core.slam_config import SlamConfig
from slam.engine import SlamEngine
from urbansg.core.records import LoopEdge
from slam.export import export_trajectories
from urbansg.evaluation.slam_sim import write_keyframes
from slam.worker import SlamWorker
from slam_testkit import SUBSET, edge_error, engine_ate


def test_three_agents_with_unknown_offsets_join_one_map(sim_keyframes, clean_run):
    engine = clean_run
    inter = [e for e in engine.loop_edges if e.target_agent != e.source_agent]
    assert len({frozenset((e.target_agent, e.source_agent)) for e in inter}) >= 2
    assert set(engine.maps.snapshot().values()) == {f"map-{sim_keyframes.records[0].agent_id}"}
    # map membership equals the connected components of agents linked by loop edges (networkx oracle)
    g = nx.Graph()
    g.add_nodes_from(engine.agents)
    g.add_edges_from((e.target_agent, e.source_agent) for e in engine.loop_edges)
    assert nx.number_connected_components(g) == len(set(engine.maps.snapshot().values()))
    errors = [edge_error(sim_keyframes, e) for e in engine.loop_edges]
    assert max(t for t, _ in errors) < 0.5 and max(r for _, r in errors) < 2.0
    # odometry alone cannot place the agents (offsets of hundreds of metres); the joined graph can
    assert engine_ate(sim_keyframes, engine) < 3.0


def test_the_world_frame_is_the_first_agents_first_keyframe(sim_keyframes, clean_run):
    first = sim_keyframes.records[0]
    keys, T = clean_run.poses()
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-3)
    assert clean_run.nodes[0] == (first.agent_id, first.seq)
    # T_world_odom maps each agent's odometry poses onto its estimated keyframe poses
    for agent, (_, T_world_odom) in clean_run.world_odom().items():
        key = clean_run.agents[agent].keys[-1]
        np.testing.assert_allclose(T_world_odom @ clean_run.T_odom[key], T[key], atol=1e-6)


def _run_with_false_edges(sim, clean, config: SlamConfig, every: int = 6, seed: int = 5):
    """Replay the clean run's verified edges, plus a wrong edge (identity between keyframes > 80 m apart
    in one joined map, as if it had passed verification) every ``every`` keyframes."""
    rng = np.random.default_rng(seed)
    by_arrival = {}
    for e in clean.loop_edges:
        by_arrival.setdefault(e.query_arrival, []).append(e)
    engine, injected = SlamEngine(config), 0
    blank = np.zeros((config.sc_rings, config.sc_sectors), dtype=np.float32)  # descriptors are unused on replay
    for arrival, r in enumerate(sim.records, start=1):
        edges = list(by_arrival.get(arrival, []))
        agent = engine.agents.get(r.agent_id)
        if agent is not None and arrival % every == 0:
            members = set(engine.maps.agents_in(engine.maps.map_of(r.agent_id)))
            prev = agent.keys[-1]
            far = [k for k in range(prev) if engine.nodes[k][0] in members
                   and np.linalg.norm(engine._positions[k] - engine._positions[prev]) > 80]
            if len(members) > 1 and far:
                k = far[int(rng.integers(len(far)))]
                edges.append(LoopEdge(arrival, *engine.nodes[k], *engine.nodes[prev], np.eye(4), "proximity",
                                      float("nan"), 0.1, 0.9))
                injected += 1
        engine.add_keyframe(r.agent_id, r.seq, arrival, r.T_odom_keyframe, blank, replay_edges=edges)
    return engine, injected


def test_injected_false_loop_edges_leave_the_error_near_the_clean_run(sim_keyframes, clean_run):
    robust, injected = _run_with_false_edges(sim_keyframes, clean_run, SlamConfig())
    true_edges = len(clean_run.loop_edges)
    assert injected >= 0.3 * true_edges and injected >= 5
    clean = engine_ate(sim_keyframes, clean_run)
    assert engine_ate(sim_keyframes, robust) < clean + 1.0
    gaussian, _ = _run_with_false_edges(sim_keyframes, clean_run, SlamConfig(robust_kernel="none"))
    assert engine_ate(sim_keyframes, gaussian) > clean + 3.0  # without the kernel the same edges do damage


def test_worker_on_the_store_publishes_revisions_like_the_engine(sim_keyframes, subset_run, duckdb_url, tmp_path):
    upgrade_to_head(duckdb_url)
    records = sim_keyframes.records[:SUBSET]
    clean_run = subset_run
    with open_store(duckdb_url) as store:
        write_keyframes(store, records)
        worker = SlamWorker(store, SlamConfig(batch_keyframes=40))
        worker.restore()
        while worker.step():
            pass
        assert slam_tables.last_consumed_arrival(store) == len(records)
        latest = store.latest_pose_revision()
        revisions = store.pose_revisions_after(0, limit=1000)
        published = slam_tables.latest_keyframe_poses(store)
        edges = slam_tables.loop_edges(store)
        paths = export_trajectories(store, tmp_path / "export")
    _check_export(paths, records, published, edges)
    assert len(revisions) == -(-len(records) // 40)
    assert {a.agent_id: a.map_id for a in latest.agents} == clean_run.maps.snapshot()
    assert any(r.cause == "map_join" for r in revisions)
    assert sum(len(r.keyframes) for r in revisions) < len(records) * len(revisions)  # deltas, not full copies
    keys, T = clean_run.poses()
    for k in keys:
        np.testing.assert_allclose(published[clean_run.nodes[k]][:3, 3], T[k][:3, 3], atol=0.02)
    assert [(e.target_agent, e.target_seq, e.source_agent, e.source_seq) for e in edges] == \
        [(e.target_agent, e.target_seq, e.source_agent, e.source_seq) for e in clean_run.loop_edges]


def _check_export(paths, records, published, edges):
    """TUM files hold each agent's published poses; gtsam reads the g2o back with every vertex and edge."""
    import gtsam

    for agent in {r.agent_id for r in records}:
        rows = np.loadtxt(paths[agent])
        seqs = sorted(s for a, s in published if a == agent)
        assert len(rows) == len(seqs)
        np.testing.assert_allclose(rows[:, 1:4], [published[(agent, s)][:3, 3] for s in seqs], atol=1e-6)
    graph, initial = gtsam.readG2o(str(paths["g2o"]), True)
    n_agents = len({r.agent_id for r in records})
    assert initial.size() == len(records)
    assert graph.size() == (len(records) - n_agents) + len(edges)
