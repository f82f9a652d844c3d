"""Issue 14: agents whose only overlap is a street driven in opposite directions join one map, and the
reversed view's pitfalls (the half-turn ambiguity of a straight street, wrong places that align) admit no wrong loop."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from urbansg.core.slam_config import SlamConfig
from urbansg.evaluation.slam_sim import lagged_order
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


@pytest.mark.parametrize("order", ["lag seed 1", "lag seed 7", "lag seed 11", "agent0 +10 s"])
def test_the_opposite_direction_join_holds_in_other_arrival_orders(opposite_keyframes, order):
    """The keyframes reach the worker in another interleaving of the two agents (each agent's own order kept):
    one map and no wrong loop in every one. In these orders, while retries looked at one agent only or the
    contradiction check was missing, the street's wrong half-turn alignment joined the maps (seeds 1, 7, 11), or a
    loop within the joined map took the half turn (agent0 +10 s)."""
    records = list(opposite_keyframes.records)
    if order.startswith("lag seed"):
        records = lagged_order(records, int(order.split()[-1]), 30.0)
    else:
        records.sort(key=lambda r: (r.stamp + (10.0 if r.agent_id == "agent0" else 0.0), r.agent_id, r.seq))
    engine = run_engine(opposite_keyframes, SlamConfig(), records=records)
    assert len(set(engine.maps.snapshot().values())) == 1
    errors = [edge_error(opposite_keyframes, e) for e in engine.loop_edges]
    assert len(errors) >= 3 and max(t for t, _ in errors) < 0.5 and max(r for _, r in errors) < 2.0, errors


def test_without_half_turn_and_sequence_checks_the_street_joins_through_a_wrong_loop(opposite_keyframes):
    """What the two checks prevent: the street looks alike both ways round, so a view driven the other way
    matches a place 15 m off with the yaw half a turn wrong, with a good fitness and a well-conditioned Hessian."""
    engine = run_engine(opposite_keyframes, SlamConfig(verify_half_turn=False, join_confirmations=0))
    errors = [edge_error(opposite_keyframes, e) for e in engine.loop_edges]
    assert max(r for _, r in errors) > 90.0


def _line_engine(monkeypatch, accept, n=6, config=None):
    """Two agents, a and b, each with ``n`` keyframes 8 m apart along one line, in separate maps, and the
    verification replaced by a script: ``accept(target (agent, seq), source (agent, seq), T_init)`` gives the
    verified transform or None. The engine's bookkeeping (pairs, retries, confirmations, conflicts) is real."""
    from slam import engine as engine_module
    from slam.engine import SlamEngine
    from slam.verification import LoopVerdict

    engine = SlamEngine(config or SlamConfig(join_confirmations=2, join_pending_m=100.0))
    engine.scripted_calls = []

    def scripted(target_scan, source_scan, T_init, config):
        t, s = target_scan, source_scan  # the scans are the (agent, seq) names, see _scan below
        engine.scripted_calls.append((t, s))
        T = accept(t, s, T_init)
        return LoopVerdict(T is not None, T_init if T is None else T, 0.5, 0.9, True, "ok" if T is not None else "no")

    monkeypatch.setattr(engine_module, "verify_loop", scripted)
    monkeypatch.setattr(SlamEngine, "_scan", lambda self, key: self.nodes[key])
    return engine


def _add(engine, agent, seq, x):
    T = np.eye(4)
    T[0, 3] = x
    desc = np.zeros((engine.params.rings, engine.params.sectors))
    engine.add_keyframe(agent, seq, len(engine.nodes) + 1, T, desc, replay_edges=[])  # no detection


def _pending(engine, target, source, T=np.eye(4)):
    from slam.engine import _PendingJoin
    from urbansg.core.records import LoopEdge

    edge = LoopEdge(0, *target, *source, T, "scancontext", 0.1, 0.5, 0.9)
    pending = _PendingJoin(edge, engine.key_of[target], engine.key_of[source])
    engine._pending_joins.append(pending)
    return pending


def test_a_join_is_confirmed_by_the_target_agents_keyframes_that_arrive_later(monkeypatch):
    """The demo's agent 2 (issue 14): its map joined in one arrival order of three. The join was found when the
    query agent's keyframe arrived; its confirmations lay ahead along the *target* agent, whose keyframes reached
    the worker later, and only the query agent's later keyframes retried it. Now either agent's do.
    Here b drove x = 40 -> 8 first; a is at x = 8 when b's last keyframe matches it, and a's next keyframes
    (x = 16, 24), arriving after that, meet b's earlier ones."""
    engine = _line_engine(monkeypatch, lambda t, s, T: T)  # every pair verifies where the join predicts
    for seq, x in enumerate((0.0, 8.0)):
        _add(engine, "a", seq, x)
    for seq, x in enumerate((40.0, 32.0, 24.0, 16.0, 8.0)):
        _add(engine, "b", seq, x)
    pending = _pending(engine, ("a", 1), ("b", 4))
    assert engine._retry_pending_joins("a", engine.key_of[("a", 1)], 10) == []  # not ahead of the pair
    _add(engine, "a", 2, 16.0)
    assert engine._retry_pending_joins("a", engine.key_of[("a", 2)], 11) == []
    assert [(e.target, e.source) for e in pending.confirmations] == [(("a", 2), ("b", 3))]
    _add(engine, "a", 3, 24.0)
    applied = engine._retry_pending_joins("a", engine.key_of[("a", 3)], 12)
    assert [(e.target, e.source) for e in applied] == [(("a", 1), ("b", 4)), (("a", 2), ("b", 3)), (("a", 3), ("b", 2))]
    assert {e.query_arrival for e in applied} == {12} and engine._pending_joins == []


def test_a_pair_is_verified_once_however_often_the_join_is_retried(monkeypatch):
    engine = _line_engine(monkeypatch, lambda t, s, T: None)  # nothing confirms
    for agent in ("a", "b"):
        for seq in range(6):
            _add(engine, agent, seq, 8.0 * seq)
    _pending(engine, ("a", 1), ("b", 1))
    for seq in range(2, 6):
        engine._retry_pending_joins("b", engine.key_of[("b", seq)], 20 + seq)
        engine._retry_pending_joins("a", engine.key_of[("a", seq)], 30 + seq)
    assert engine.scripted_calls and len(engine.scripted_calls) == len(set(engine.scripted_calls))


def test_confirmations_found_in_different_tries_add_up_and_are_other_views(monkeypatch):
    """One try may find one confirmation and a later one the second: they count together. A confirmation
    shares no keyframe with the join or with another confirmation, nor one within join_confirm_spacing of
    them (the same view twice is not sequence consistency)."""
    engine = _line_engine(monkeypatch, lambda t, s, T: np.eye(4), config=SlamConfig(join_confirmations=2,
                                                                                   join_pending_m=100.0,
                                                                                   join_confirm_neighbours=1))
    for agent in ("a", "b"):
        for seq in range(2):
            _add(engine, agent, seq, 8.0 * seq)
    pending = _pending(engine, ("a", 1), ("b", 1))
    _add(engine, "b", 2, 16.0)
    assert engine._retry_pending_joins("b", engine.key_of[("b", 2)], 40) == []  # a/2 is not there yet
    _add(engine, "a", 2, 16.0)
    assert engine._retry_pending_joins("a", engine.key_of[("a", 2)], 41) == []
    assert [(e.target, e.source) for e in pending.confirmations] == [(("a", 2), ("b", 2))]  # one of two
    _add(engine, "b", 3, 24.0)
    _add(engine, "a", 3, 24.0)
    applied = engine._retry_pending_joins("a", engine.key_of[("a", 3)], 42)
    assert [(e.target, e.source) for e in applied] == [(("a", 1), ("b", 1)), (("a", 2), ("b", 2)), (("a", 3), ("b", 3))]
    used = [k for e in applied for k in (e.target, e.source)]
    assert len(used) == len(set(used))


def test_a_refusal_drops_the_waiting_join(monkeypatch):
    shifted = np.eye(4)
    shifted[0, 3] = 5.0  # verified 5 m away from where the join predicts: evidence against it
    engine = _line_engine(monkeypatch, lambda t, s, T: T @ shifted)
    for agent in ("a", "b"):
        for seq in range(3):
            _add(engine, agent, seq, 8.0 * seq)
    _pending(engine, ("a", 1), ("b", 1))
    assert engine._retry_pending_joins("b", engine.key_of[("b", 2)], 50) == [] and engine._pending_joins == []


def test_two_contradicting_joins_between_the_same_maps_are_both_dropped_and_their_views_no_longer_join(monkeypatch):
    """The symmetric street (procedural seed 3): turned by half a turn about the point midway between two agents
    meeting head-on, the street looks alike, and that wrong alignment lines up along both sequences; it and the
    true one are verified near each other. A join confirmed while another waiting join disagrees with it is
    not applied; every join waiting between the two maps is dropped and their keyframes are ambiguous."""
    engine = _line_engine(monkeypatch, lambda t, s, T: T)  # every pair verifies where it is asked to
    for agent in ("a", "b"):
        for seq in range(6):
            _add(engine, agent, seq, 8.0 * seq)
    half_turn = np.diag([-1.0, -1.0, 1.0, 1.0])
    rival = _pending(engine, ("a", 4), ("b", 4), half_turn)
    _pending(engine, ("a", 1), ("b", 1))
    engine._retry_pending_joins("b", engine.key_of[("b", 3)], 60)
    applied = engine._retry_pending_joins("b", engine.key_of[("b", 5)], 61)
    assert applied == [] and engine._pending_joins == []
    assert {engine.key_of[k] for k in (("a", 1), ("b", 1), ("a", 4), ("b", 4))} <= engine._ambiguous
    assert rival not in engine._pending_joins
