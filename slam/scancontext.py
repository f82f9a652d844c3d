"""Scan Context place descriptor, written from the paper (Kim & Kim, IROS 2018).

A scan's top view is split into ``rings`` radial x ``sectors`` azimuthal bins out to ``max_radius``;
each cell holds the highest point in it (z + ``height_offset``, 0 when empty). Rotating the sensor
about z by k sectors rolls the descriptor's columns by k. The ring key (occupied fraction of each
ring) is rotation invariant and narrows the search; candidates are then compared by the mean
over sectors of (1 - cosine) between columns, minimised over column shifts - computed for all
shifts at once by FFT cross-correlation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ScanContextParams:
    rings: int = 20
    sectors: int = 60
    max_radius: float = 80.0
    height_offset: float = 2.0

    @property
    def sector_angle(self) -> float:
        return 2.0 * np.pi / self.sectors


def descriptor(points: np.ndarray, params: ScanContextParams = ScanContextParams()) -> np.ndarray:
    """(rings, sectors) float32 max-height image of (N, >=3) sensor-frame points."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    keep = (r < params.max_radius) & np.isfinite(r)
    xyz, r = xyz[keep], r[keep]
    theta = np.mod(np.arctan2(xyz[:, 1], xyz[:, 0]), 2.0 * np.pi)
    ring = np.minimum((r * (params.rings / params.max_radius)).astype(np.int64), params.rings - 1)
    sector = np.minimum((theta / params.sector_angle).astype(np.int64), params.sectors - 1)
    cells = np.zeros(params.rings * params.sectors)
    # Heights below the offset plane clip to 0, the paper's value for an empty cell.
    np.maximum.at(cells, ring * params.sectors + sector, np.maximum(xyz[:, 2] + params.height_offset, 0.0))
    return cells.reshape(params.rings, params.sectors).astype(np.float32)


def ring_key(desc: np.ndarray) -> np.ndarray:
    """(rings,) float32: the fraction of occupied sectors per ring (the paper's rotation-invariant key)."""
    return (np.asarray(desc) > 0).mean(axis=1).astype(np.float32)


@dataclass(frozen=True)
class SpectralDescriptor:
    """Column-normalised descriptor and column mask in the frequency domain, for FFT distances."""

    columns_f: np.ndarray  # (rings, sectors) complex: FFT along sectors of unit-length columns
    mask_f: np.ndarray  # (sectors,) complex: FFT of the non-empty-column mask


def spectral(desc: np.ndarray) -> SpectralDescriptor:
    d = np.asarray(desc, dtype=np.float64)
    norms = np.linalg.norm(d, axis=0)
    valid = norms > 0
    unit = np.where(valid, d / np.where(valid, norms, 1.0), 0.0)
    return SpectralDescriptor(np.fft.fft(unit, axis=1), np.fft.fft(valid.astype(np.float64)))


def shift_distances(query: SpectralDescriptor, candidates: list[SpectralDescriptor]) -> np.ndarray:
    """(len(candidates), sectors): distance for every column shift n, where shift n pairs
    query column j with candidate column j + n. Only column pairs that are both non-empty count."""
    if not candidates:
        return np.zeros((0, query.mask_f.shape[0]))
    C = np.stack([c.columns_f for c in candidates])  # (K, rings, sectors)
    M = np.stack([c.mask_f for c in candidates])  # (K, sectors)
    # Circular cross-correlation sum_j q[j] c[j+n] = ifft(conj(fft q) * fft c).
    cos_sum = np.fft.ifft(np.conj(query.columns_f)[None] * C, axis=2).real.sum(axis=1)
    pairs = np.rint(np.fft.ifft(np.conj(query.mask_f)[None] * M, axis=1).real)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(pairs > 0, 1.0 - cos_sum / np.maximum(pairs, 1.0), 1.0)


def best_shift(query: SpectralDescriptor, candidates: list[SpectralDescriptor]) -> tuple[np.ndarray, np.ndarray]:
    """(distances (K,), shifts (K,)) minimised over column shifts."""
    d = shift_distances(query, candidates)
    if len(d) == 0:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    shifts = d.argmin(axis=1)
    return d[np.arange(len(d)), shifts], shifts


def yaw_of_shift(shift: int, params: ScanContextParams = ScanContextParams()) -> float:
    """Yaw (rad) of T_candidate_query for a best shift: query column j sits at candidate column j + shift,
    i.e. a query-frame direction at angle a is at angle a + shift * sector_angle in the candidate frame."""
    s = int(shift) % params.sectors
    if s > params.sectors // 2:
        s -= params.sectors
    return s * params.sector_angle
