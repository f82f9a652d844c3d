"""Loop verification on simulated scans: the same place is accepted with the true transform, wrong places are not."""
from __future__ import annotations

import numpy as np
import pytest

from slam import scancontext as sc
from urbansg.core.slam_config import SlamConfig
from slam.verification import prepare_for_matching, static_points, verify_loop
from slam_testkit import labels_of
from urbansg.core.geometry import pose_error, pose_from_xy_yaw


# the stage limits of before verify_coarse_max_iterations / verify_fine_max_iterations (20 per stage)
TWENTY_ITERATIONS = dict(verify_coarse_max_iterations=20, verify_fine_max_iterations=20)


def _by_key(sim):
    return {(r.agent_id, r.seq): r for r in sim.records}


def _verify(sim, a, b, config=SlamConfig()):
    recs = _by_key(sim)
    ra, rb = recs[a], recs[b]
    pa, pb = ra.points(), rb.points()
    _, shift = sc.best_shift(sc.spectral(sc.descriptor(static_points(pb, labels_of(rb)))),
                             [sc.spectral(sc.descriptor(static_points(pa, labels_of(ra))))])
    T_init = pose_from_xy_yaw(0.0, 0.0, sc.yaw_of_shift(int(shift[0])))
    return verify_loop(prepare_for_matching(pa, labels_of(ra), config),
                       prepare_for_matching(pb, labels_of(rb), config), T_init, config)


def _pairs(sim, lo, hi, other_agent=True):
    gt = sim.gt_T_world_keyframe
    keys = sorted(gt)
    out = []
    for a in keys:
        for b in keys:
            if (a[0] != b[0]) == other_agent and lo <= np.linalg.norm(gt[a][:3, 3] - gt[b][:3, 3]) < hi:
                out.append((a, b))
    return out


def _near_mid_far_pairs(sim_keyframes, seed: int, n_mid: int, n_far: int = 8) -> list:
    """6 pairs under 2 m apart, ``n_mid`` at 3-10 m and ``n_far`` over 60 m (true and false candidates), drawn with
    ``seed``."""
    rng = np.random.default_rng(seed)
    near, mid, far = (_pairs(sim_keyframes, lo, hi) for lo, hi in ((0.0, 2.0), (3.0, 10.0), (60.0, 1e9)))
    return [near[i] for i in rng.choice(len(near), 6, replace=False)] + \
        [mid[i] for i in rng.choice(len(mid), n_mid, replace=False)] + \
        [far[i] for i in rng.choice(len(far), n_far, replace=False)]


def _same_decisions(sim_keyframes, chosen, config, oracle_config, exact: bool = True) -> tuple[list, list]:
    """Verify ``chosen`` with both configs; assert the same pairs are accepted (at least 3), at bit-for-bit the same
    transforms and fitness (``exact``) or within 1 mm / 0.01 deg; returns both lists of results."""
    results = [_verify(sim_keyframes, a, b, config) for a, b in chosen]
    oracle = [_verify(sim_keyframes, a, b, oracle_config) for a, b in chosen]
    assert [v.accepted for v in results] == [v.accepted for v in oracle]
    assert sum(v.accepted for v in oracle) >= 3
    for v, o in zip(results, oracle):
        if o.accepted and exact:
            np.testing.assert_array_equal(v.T_target_source, o.T_target_source)
            assert v.fitness == o.fitness
        elif o.accepted:
            t_err, r_err = pose_error(o.T_target_source, v.T_target_source)
            assert t_err < 1e-3 and np.degrees(r_err) < 0.01
    return results, oracle


def test_the_same_place_seen_by_two_agents_is_accepted_with_the_true_transform(sim_keyframes):
    a, b = _pairs(sim_keyframes, 0.0, 1.5)[0]
    verdict = _verify(sim_keyframes, a, b)
    assert verdict.accepted, verdict.reason
    T_true = np.linalg.inv(sim_keyframes.gt_T_world_keyframe[a]) @ sim_keyframes.gt_T_world_keyframe[b]
    t_err, r_err = pose_error(T_true, verdict.T_target_source)
    assert t_err < 0.2
    assert np.degrees(r_err) < 1.0


def test_wrong_places_are_rejected(sim_keyframes):
    rng = np.random.default_rng(0)
    far = _pairs(sim_keyframes, 60.0, 1e9)
    chosen = [far[i] for i in rng.choice(len(far), 12, replace=False)]
    verdicts = [_verify(sim_keyframes, a, b) for a, b in chosen]
    assert not [v for v in verdicts if v.accepted]
    assert {v.reason.split()[0] for v in verdicts} <= {"fitness", "inlier", "offset", "not", "coarse"}


def test_a_lax_configuration_would_accept_a_wrong_place(sim_keyframes):
    """The criteria matter: with no inlier or offset criterion some wrong place gets through."""
    lax = SlamConfig(verify_min_inlier_ratio=0.0, verify_max_translation=1e9, verify_max_fitness=10.0)
    rng = np.random.default_rng(1)
    far = _pairs(sim_keyframes, 60.0, 1e9)
    chosen = [far[i] for i in rng.choice(len(far), 6, replace=False)]
    assert any(_verify(sim_keyframes, a, b, lax).accepted for a, b in chosen)


def test_dynamic_classes_are_dropped_before_matching():
    pts = np.arange(24, dtype=np.float32).reshape(6, 4)
    classes = np.array([10, 30, 31, 252, 40, 50], dtype=np.uint32)
    labels = classes | (np.arange(6, dtype=np.uint32) + 7) << 16  # instance ids in the upper bits
    kept = static_points(pts, labels)
    np.testing.assert_array_equal(kept, pts[4:])
    assert static_points(pts, None) is pts


def _canyon(rng: np.random.Generator, x0: float, doors: np.ndarray | None, n: int = 16_000) -> np.ndarray:
    """A scan at world (x0, 0) in a straight street: ground, walls at y = +-6 and, when ``doors`` (world x of
    recess edges, irregular) is given, 1 m deep recesses between every other pair of edges with their side faces
    and a building across the street at x = 30; in the scan's own frame."""
    x = rng.uniform(x0 - 40, x0 + 40, n // 2)
    recessed = (np.searchsorted(doors, x) % 2 == 1) if doors is not None else np.zeros(len(x), bool)
    walls = np.column_stack([x, np.where(rng.random(n // 2) < 0.5, -1.0, 1.0) * (6.0 + recessed),
                             rng.uniform(0, 8, n // 2)])
    ground = np.column_stack([rng.uniform(x0 - 40, x0 + 40, n // 2), rng.uniform(-6, 6, n // 2), np.zeros(n // 2)])
    parts = [walls, ground]
    if doors is not None:
        edges = doors[np.abs(doors - x0) < 40]
        k = len(edges) * 300
        parts.append(np.column_stack([np.repeat(edges, 300), np.where(rng.random(k) < 0.5, -1.0, 1.0) *
                                      rng.uniform(6.0, 7.0, k), rng.uniform(0, 8, k)]))
        m = n // 8  # and a building across the end of the street (a T-junction ahead)
        parts.append(np.column_stack([np.full(m, 30.0), rng.uniform(-6, 6, m), rng.uniform(0, 8, m)]))
    points = np.vstack(parts)
    points[:, 0] -= x0
    return np.column_stack([points + rng.normal(0, 0.01, points.shape), np.zeros(len(points))]).astype(np.float32)


@pytest.mark.parametrize("recesses", [False, True])
def test_a_match_that_cannot_tell_where_along_a_street_canyon_is_rejected(recesses):
    """Two scans 2 m apart along a featureless canyon align with a good fitness at the wrong offset (the
    prediction, 0 m): the Hessian flags it; the same street with irregular doorway recesses and a T-junction ahead is accepted at the
    true 2 m."""
    rng = np.random.default_rng(11)
    config = SlamConfig(**TWENTY_ITERATIONS)  # the featureless slide takes more than the default stage limits
    doors = np.cumsum(rng.uniform(1.5, 6.0, 40)) - 60.0 if recesses else None
    target = prepare_for_matching(_canyon(rng, 0.0, doors), None, config)
    source = prepare_for_matching(_canyon(rng, 2.0, doors), None, config)
    verdict = verify_loop(target, source, np.eye(4), config)
    default = verify_loop(target, source, np.eye(4), SlamConfig())
    if recesses:
        assert verdict.accepted, verdict.reason
        assert abs(verdict.T_target_source[0, 3] - 2.0) < 0.2
        assert default.accepted and np.array_equal(default.T_target_source, verdict.T_target_source)
    else:
        assert not verdict.accepted and verdict.reason.startswith("degenerate"), verdict.reason
        assert not default.accepted, default.reason  # (it does not converge within the default limits)
        lax = verify_loop(target, source, np.eye(4), SlamConfig(verify_min_eigenvalue=0.0, **TWENTY_ITERATIONS))
        assert lax.accepted and abs(lax.T_target_source[0, 3] - 2.0) > 1.0  # what the check prevents


@pytest.mark.parametrize("offset", [2.0, 5.0])
def test_the_looser_fitness_of_map_joins_still_refuses_a_canyon_slide(offset):
    """Matches between two maps may have a fitness up to ``verify_max_fitness_join`` (head-on views, issue 14),
    but the street-canyon check still applies to them: a featureless canyon seen 2 and 5 m apart (the Oxford
    wrong loops slid 3.9 and 6.4 m) is refused as degenerate, and would have slid without the check."""
    rng = np.random.default_rng(11)
    base = SlamConfig(**TWENTY_ITERATIONS)  # the featureless slide takes more than the default stage limits
    join = base.model_copy(update={"verify_max_fitness": base.verify_max_fitness_join})
    target = prepare_for_matching(_canyon(rng, 0.0, None), None, join)
    source = prepare_for_matching(_canyon(rng, offset, None), None, join)
    verdict = verify_loop(target, source, np.eye(4), join)
    assert not verdict.accepted and verdict.reason.startswith("degenerate"), verdict.reason
    default = SlamConfig()
    assert not verify_loop(target, source, np.eye(4),
                           default.model_copy(update={"verify_max_fitness": default.verify_max_fitness_join})).accepted
    lax = verify_loop(target, source, np.eye(4), join.model_copy(update={"verify_min_eigenvalue": 0.0}))
    assert lax.accepted and abs(lax.T_target_source[0, 3] - offset) > 1.0


def test_the_coarse_fitness_bound_refuses_only_what_the_fine_stage_would_refuse(sim_keyframes):
    """``verify_coarse_fitness_factor`` skips the fine stage when the coarse fitness is far above the limit. Oracle:
    the full two-stage verification (the bound off) of the same pairs - near ones (accepted), a few metres apart
    and far ones (refused) - accepts exactly the same pairs with bit-for-bit the same transforms; the bound is
    exercised (some pairs are refused by it) and it is what this test checks (a bound of 0.5x refuses a pair the
    full verification accepts)."""
    chosen = _near_mid_far_pairs(sim_keyframes, seed=2, n_mid=6)
    bounded, full = SlamConfig(), SlamConfig(verify_coarse_fitness_factor=0.0)
    assert bounded.verify_coarse_fitness_factor > 0
    with_bound, oracle = _same_decisions(sim_keyframes, chosen, bounded, full)
    skipped = [v for v in with_bound if v.reason.startswith("coarse fitness")]
    assert skipped and all(not o.accepted for v, o in zip(with_bound, oracle) if v.reason.startswith("coarse fitness"))
    too_tight = SlamConfig(verify_coarse_fitness_factor=0.5)
    assert any(o.accepted and not _verify(sim_keyframes, a, b, too_tight).accepted
               for (a, b), o in zip(chosen, oracle))


def test_the_stage_iteration_limits_keep_every_match_that_converges_within_them(sim_keyframes):
    """``verify_coarse_max_iterations`` / ``verify_fine_max_iterations`` (10) stop GICP sooner than the 20 iterations
    per stage before. Oracle: the same pairs verified with 20 per stage. GICP stops when it converges, so every pair
    accepted with 20 is accepted with the limits at bit-for-bit the same transform and fitness, and nothing new is
    accepted; the limit is exercised (some candidate runs out of coarse iterations), and one iteration per stage
    would refuse a pair that 20 accept (the comparison can fail)."""
    chosen = _near_mid_far_pairs(sim_keyframes, seed=3, n_mid=8)
    limited = SlamConfig()
    assert limited.verify_coarse_max_iterations < limited.verify_max_iterations
    with_limits, oracle = _same_decisions(sim_keyframes, chosen, limited, SlamConfig(**TWENTY_ITERATIONS))
    assert any(v.reason == "not converged" and o.reason != "not converged" for v, o in zip(with_limits, oracle))
    one = SlamConfig(verify_coarse_max_iterations=1, verify_fine_max_iterations=1)
    assert any(o.accepted and not _verify(sim_keyframes, a, b, one).accepted for (a, b), o in zip(chosen, oracle))


def test_a_sparser_coarse_source_accepts_the_same_pairs_at_the_same_transforms(sim_keyframes, monkeypatch):
    """``verify_coarse_voxel`` (1 m) aligns a sparser copy of the source in the coarse stage. Oracle: the coarse stage
    on the full scan (``verify_coarse_voxel=0``): the same pairs are accepted, at transforms within 1 mm / 0.01 deg
    (the fine stage on the full scans decides both); the copy is sparser, built once, and what the coarse stage
    aligns (the fine stage the full scan)."""
    import slam.verification as verification

    sources = []
    register = verification.register
    monkeypatch.setattr(verification, "register",
                        lambda t, s, *a: sources.append((a[1].max_correspondence_distance, len(s))) or register(t, s, *a))
    chosen = _near_mid_far_pairs(sim_keyframes, seed=4, n_mid=8, n_far=6)
    sparse, full = SlamConfig(), SlamConfig(verify_coarse_voxel=0.0)
    assert sparse.verify_coarse_voxel > sparse.scan_voxel
    with_sparse, _ = _same_decisions(sim_keyframes, chosen, sparse, full, exact=False)
    recs = _by_key(sim_keyframes)
    scan = prepare_for_matching(recs[chosen[0][1]].points(), labels_of(recs[chosen[0][1]]), sparse)
    assert len(scan.coarser(1.0)) < len(scan) / 2 and scan.coarser(1.0) is scan.coarser(1.0)
    sources.clear()
    target = prepare_for_matching(recs[chosen[0][0]].points(), labels_of(recs[chosen[0][0]]), sparse)
    assert verify_loop(target, scan, with_sparse[0].T_target_source, sparse).accepted
    assert sources == [(sparse.verify_coarse_corr, len(scan.coarser(1.0))), (sparse.verify_fine_corr, len(scan))]
