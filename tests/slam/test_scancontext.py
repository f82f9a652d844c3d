"""Scan Context against brute-force computations written straight from the paper's definitions."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from slam import scancontext as sc
from slam.candidates import ScanContextIndex

P = sc.ScanContextParams()


def brute_descriptor(points, params=P):
    desc = np.zeros((params.rings, params.sectors))
    for x, y, z in points[:, :3]:
        r = np.hypot(x, y)
        if r >= params.max_radius:
            continue
        a = np.arctan2(y, x) % (2 * np.pi)
        i = min(int(r / (params.max_radius / params.rings)), params.rings - 1)
        j = min(int(a / (2 * np.pi / params.sectors)), params.sectors - 1)
        desc[i, j] = max(desc[i, j], max(z + params.height_offset, 0.0))
    return desc


def brute_distance(q, c):
    """min over shifts n of the mean over both-non-empty columns of 1 - cos(q_j, c_{j+n})."""
    best, best_n = np.inf, -1
    S = q.shape[1]
    for n in range(S):
        terms = []
        for j in range(S):
            a, b = q[:, j], c[:, (j + n) % S]
            if np.linalg.norm(a) > 0 and np.linalg.norm(b) > 0:
                terms.append(1 - a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
        d = np.mean(terms) if terms else 1.0
        if d < best - 1e-12:
            best, best_n = d, n
    return best, best_n


def cell_centred_cloud(rng, n=400):
    """Points at random cell centres (away from bin edges) so a k-sector rotation maps cells exactly."""
    ring = rng.integers(0, P.rings, n)
    sector = rng.integers(0, P.sectors, n)
    r = (ring + rng.uniform(0.2, 0.8, n)) * (P.max_radius / P.rings)
    a = (sector + rng.uniform(0.2, 0.8, n)) * P.sector_angle
    return np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-1.5, 8.0, n)]


def rotate_z(points, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.c_[c * points[:, 0] - s * points[:, 1], s * points[:, 0] + c * points[:, 1], points[:, 2]]


def test_descriptor_matches_brute_force():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-90, 90, (3000, 2)), rng.uniform(-3, 10, 3000)]
    np.testing.assert_allclose(sc.descriptor(pts), brute_descriptor(pts), atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31), st.integers(-59, 59))
def test_rotating_by_k_sectors_rolls_the_columns_by_k(seed, k):
    pts = cell_centred_cloud(np.random.default_rng(seed))
    d0 = sc.descriptor(pts)
    d1 = sc.descriptor(rotate_z(pts, k * P.sector_angle))
    np.testing.assert_array_equal(d1, np.roll(d0, k, axis=1))
    np.testing.assert_array_equal(sc.ring_key(d1), sc.ring_key(d0))


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31))
def test_fft_shift_distance_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    q = np.where(rng.random((P.rings, P.sectors)) < 0.6, rng.uniform(0, 9, (P.rings, P.sectors)), 0.0)
    cands = [np.where(rng.random(q.shape) < 0.6, rng.uniform(0, 9, q.shape), 0.0) for _ in range(3)]
    cands.append(np.roll(q, int(rng.integers(60)), axis=1))
    dist, shift = sc.best_shift(sc.spectral(q), [sc.spectral(c) for c in cands])
    for c, d, s in zip(cands, dist, shift):
        bd, bn = brute_distance(q, c)
        assert d == pytest.approx(bd, abs=1e-9)
        assert sc.shift_distances(sc.spectral(q), [sc.spectral(c)])[0][bn] == pytest.approx(bd, abs=1e-9)
    assert dist[-1] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("k", [0, 7, 29, 31, -13])
def test_best_shift_gives_the_yaw_between_scans(k):
    """The yaw of T_candidate_query, applied to query points, brings them into the candidate frame."""
    rng = np.random.default_rng(k + 100)
    cand_pts = cell_centred_cloud(rng, 800)
    yaw = k * P.sector_angle
    query_pts = rotate_z(cand_pts, -yaw)  # the same place seen with the sensor turned by +yaw
    dist, shift = sc.best_shift(sc.spectral(sc.descriptor(query_pts)), [sc.spectral(sc.descriptor(cand_pts))])
    assert dist[0] == pytest.approx(0.0, abs=1e-9)
    est = sc.yaw_of_shift(int(shift[0]))
    np.testing.assert_allclose(rotate_z(query_pts, est), cand_pts, atol=1e-9)


@pytest.mark.parametrize("backend", ["faiss", "brute"])
def test_ring_key_search_equals_exhaustive_search(backend):
    rng = np.random.default_rng(3)
    descs = [np.where(rng.random((P.rings, P.sectors)) < rng.uniform(0.1, 0.9), 1.0, 0.0) for _ in range(300)]
    index = ScanContextIndex(P, backend)
    for key, d in enumerate(descs):
        index.add(key, d)
    keys = np.stack([sc.ring_key(d) for d in descs]).astype(np.float64)
    for q in descs[:20]:
        rk = sc.ring_key(q)
        exhaustive = np.argsort(((keys - rk) ** 2).sum(axis=1), kind="stable")[:10]
        found = index.ring_key_neighbours(rk, 10)
        # equal as sets up to ties at the 10th distance
        d = ((keys - rk) ** 2).sum(axis=1)
        assert np.allclose(np.sort(d[found]), np.sort(d[exhaustive]), atol=1e-6)


def test_query_excludes_keys_and_ranks_by_shift_distance():
    rng = np.random.default_rng(4)
    descs = [np.where(rng.random((P.rings, P.sectors)) < 0.5, rng.uniform(0, 5, (P.rings, P.sectors)), 0.0)
             for _ in range(50)]
    index = ScanContextIndex(P, "brute")
    for key, d in enumerate(descs):
        index.add(key, d)
    query = np.roll(descs[17], 5, axis=1)
    found = index.query(query, 10)
    assert found[0].key == 17 and found[0].distance == pytest.approx(0.0, abs=1e-9)
    assert [c.distance for c in found] == sorted(c.distance for c in found)
    assert all(c.key != 17 for c in index.query(query, 10, excluded={17}))
