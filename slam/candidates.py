"""Loop candidates: Scan Context search over every agent's keyframes, and proximity within a joined map.

Nodes are integer keys (the worker numbers keyframes in arrival order). The ring-key index is
exhaustive (faiss IndexFlatL2, or numpy for tests) so a new keyframe is searchable at once, with
no periodic tree rebuild.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam import scancontext as sc


@dataclass(frozen=True)
class ScanCandidate:
    key: int
    distance: float  # column-shift distance (0 = identical)
    shift: int  # best column shift, see scancontext.yaw_of_shift


class ScanContextIndex:
    def __init__(self, params: sc.ScanContextParams = sc.ScanContextParams(), backend: str = "faiss"):
        self.params = params
        self.backend = backend
        self._keys: list[int] = []
        self._spectral: list[sc.SpectralDescriptor] = []
        self._ring_keys = np.zeros((0, params.rings), dtype=np.float32)
        self._faiss = None
        if backend == "faiss":
            import faiss

            # one query vector at a time gains nothing from OpenMP; its spinning threads fought GTSAM's TBB workers
            # for the two cores (docs/BENCHMARKS.md, "Peers and floors")
            faiss.omp_set_num_threads(1)
            self._faiss = faiss.IndexFlatL2(params.rings)
        elif backend != "brute":
            raise ValueError(f"ring-key search backend {backend!r}: expected 'faiss' or 'brute'")

    def __len__(self) -> int:
        return len(self._keys)

    def add(self, key: int, desc: np.ndarray) -> None:
        rk = sc.ring_key(desc)[None]
        self._keys.append(key)
        self._spectral.append(sc.spectral(desc))
        if self._faiss is not None:
            self._faiss.add(rk)
        else:
            self._ring_keys = np.vstack([self._ring_keys, rk])

    def ring_key_neighbours(self, rk: np.ndarray, k: int) -> np.ndarray:
        """Row indices of the k nearest ring keys (L2), nearest first."""
        k = min(k, len(self._keys))
        if k == 0:
            return np.zeros(0, dtype=np.int64)
        if self._faiss is not None:
            _, idx = self._faiss.search(np.asarray(rk, dtype=np.float32)[None], k)
            return idx[0][idx[0] >= 0]
        d = ((self._ring_keys - rk[None]) ** 2).sum(axis=1)
        return np.argsort(d, kind="stable")[:k]

    def query(self, desc: np.ndarray, n_candidates: int, excluded: set[int] = frozenset()) -> list[ScanCandidate]:
        """The ``n_candidates`` nearest by ring key (minus ``excluded`` keys), ranked by column-shift distance."""
        rows = self.ring_key_neighbours(sc.ring_key(desc), n_candidates + len(excluded))
        rows = [int(r) for r in rows if self._keys[int(r)] not in excluded][:n_candidates]
        dist, shift = sc.best_shift(sc.spectral(desc), [self._spectral[r] for r in rows])
        found = [ScanCandidate(self._keys[r], float(d), int(s)) for r, d, s in zip(rows, dist, shift)]
        return sorted(found, key=lambda c: (c.distance, c.key))


def proximity_candidates(position: np.ndarray, positions: np.ndarray, keys: np.ndarray, radius: float) -> list[int]:
    """Keys whose positions lie within ``radius`` of ``position``, nearest first."""
    if len(keys) == 0:
        return []
    d = np.linalg.norm(positions - position[None], axis=1)
    near = np.flatnonzero(d <= radius)
    return [int(keys[i]) for i in near[np.argsort(d[near], kind="stable")]]
