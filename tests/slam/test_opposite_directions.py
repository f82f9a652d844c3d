"""Issue 14: agents whose only overlap is a street driven in opposite directions join one map, and the
reversed view's pitfalls (the half-turn ambiguity of a straight street, wrong places that align) admit no wrong loop."""
from __future__ import annotations

import dataclasses

import numpy as np

from urbansg.core.slam_config import SlamConfig
from slam_testkit import edge_error, run_engine
from urbansg.core.geometry import pose_error


def _perfect_odometry(sim):
    """The same sweeps with drift-free odometry, so each agent's T_world_odom has one true value."""
    records = tuple(dataclasses.replace(r, T_odom_keyframe=sim.T_odom_world[r.agent_id] @
                                        sim.gt_T_world_keyframe[(r.agent_id, r.seq)]) for r in sim.records)
    return dataclasses.replace(sim, records=records)


def _se3_error(T_ref: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    t_err, r_err = pose_error(T_ref, T)
    return t_err, float(np.degrees(r_err))


def test_the_route_overlaps_only_in_opposite_directions(opposite_keyframes):
    gt = opposite_keyframes.gt_T_world_keyframe
    a = [T for (agent, _), T in gt.items() if agent == "agent0"]
    b = [T for (agent, _), T in gt.items() if agent == "agent1"]
    close = [(Ta, Tb) for Ta in a for Tb in b if np.linalg.norm(Ta[:2, 3] - Tb[:2, 3]) < 10.0]
    assert len(close) > 50
    heading = [abs(np.degrees(np.arccos(np.clip(Ta[:3, 0] @ Tb[:3, 0], -1, 1)))) for Ta, Tb in close]
    assert min(heading) > 150.0  # every meeting is head-on


def test_agents_meeting_only_in_opposite_directions_join_one_map(opposite_keyframes):
    sim = _perfect_odometry(opposite_keyframes)
    engine = run_engine(sim, SlamConfig())
    assert set(engine.maps.snapshot().values()) == {"map-agent0"}
    joins = [e for e in engine.loop_edges if e.target_agent != e.source_agent]
    assert joins and joins[0].kind == "scancontext"
    errors = [edge_error(sim, e) for e in engine.loop_edges]
    assert max(t for t, _ in errors) < 0.5 and max(r for _, r in errors) < 2.0  # no wrong loop
    # the world frame is agent0's first keyframe: the true T_world_odom of each agent follows from ground truth
    T_world0 = np.linalg.inv(sim.gt_T_world_keyframe[("agent0", 0)])
    for agent, (_, T_world_odom) in engine.world_odom().items():
        t_err, r_err = _se3_error(T_world0 @ np.linalg.inv(sim.T_odom_world[agent]), T_world_odom)
        assert t_err < 0.5 and r_err < 1.0, (agent, t_err, r_err)


def test_with_drift_the_opposite_direction_join_admits_no_wrong_loop(opposite_keyframes):
    engine = run_engine(opposite_keyframes, SlamConfig())
    assert set(engine.maps.snapshot().values()) == {"map-agent0"}
    errors = [edge_error(opposite_keyframes, e) for e in engine.loop_edges]
    assert len(errors) >= 3 and max(t for t, _ in errors) < 0.5 and max(r for _, r in errors) < 2.0


def test_without_half_turn_and_sequence_checks_the_street_joins_through_a_wrong_loop(opposite_keyframes):
    """What the two checks prevent: the street looks alike both ways round, so a view driven the other way
    matches a place 15 m off with the yaw half a turn wrong, with a good fitness and a well-conditioned Hessian."""
    engine = run_engine(opposite_keyframes, SlamConfig(verify_half_turn=False, join_confirmations=0))
    errors = [edge_error(opposite_keyframes, e) for e in engine.loop_edges]
    assert max(r for _, r in errors) > 90.0



def test_confirmations_found_in_different_tries_add_up(monkeypatch):
    """Where agents meet head-on, one try of a join may find only one counterpart (the other agent's next keyframes
    have not arrived, the query agent is leaving the street): the confirmations of successive tries count
    together, a later try does not verify the pairs found before again, and a refusal drops the waiting join.
    (Before, a join whose tries each found one of its two confirmations never joined: the showcase demo's agent 2
    on one arrival order.) The geometry of each try is the real engine's; here it is replaced by a script."""
    from slam.engine import SlamEngine, _PendingJoin
    from urbansg.core.records import LoopEdge

    engine = SlamEngine(SlamConfig(join_confirmations=2, join_pending_m=100.0))
    desc = np.zeros((engine.params.rings, engine.params.sectors))
    for agent in ("a", "b"):
        for seq in range(4):
            T = np.eye(4)
            T[0, 3] = 8.0 * seq
            engine.add_keyframe(agent, seq, len(engine.nodes), T, desc, replay_edges=[])  # no detection
    assert engine.maps.map_of("a") != engine.maps.map_of("b")
    join = LoopEdge(0, "a", 1, "b", 1, np.eye(4), "scancontext", 0.1, 0.5, 0.9)
    confirm = [LoopEdge(0, "a", 0, "b", 2, np.eye(4), "proximity", float("nan"), 0.9, 0.9),
               LoopEdge(0, "a", 2, "b", 3, np.eye(4), "proximity", float("nan"), 0.9, 0.9)]
    seen_have = []

    def scripted(self, arrival, target, source, T, upto=None, either_side=False, have=()):
        seen_have.append(tuple(have))
        return [confirm[len(have)]], False

    monkeypatch.setattr(SlamEngine, "_confirm_join", scripted)
    engine._pending_joins = [_PendingJoin(join, engine.key_of[("a", 1)], engine.key_of[("b", 1)], 1e9, ())]
    assert engine._retry_pending_joins("b", engine.key_of[("b", 3)], 50) == []  # one of two so far: waits
    applied = engine._retry_pending_joins("b", engine.key_of[("b", 3)], 51)
    assert [(e.target_seq, e.source_seq) for e in applied] == [(1, 1), (0, 2), (2, 3)]
    assert {e.query_arrival for e in applied} == {51} and seen_have == [(), (confirm[0],)]
    assert engine._pending_joins == []

    monkeypatch.setattr(SlamEngine, "_confirm_join", lambda self, *a, **k: ([], True))
    engine._pending_joins = [_PendingJoin(join, engine.key_of[("a", 1)], engine.key_of[("b", 1)], 1e9, (confirm[0],))]
    assert engine._retry_pending_joins("b", engine.key_of[("b", 3)], 52) == [] and engine._pending_joins == []
