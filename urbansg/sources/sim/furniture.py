"""Street furniture along the kerbs: poles, traffic signs, parked cars (and street trees), seeded."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path as MplPath
from scipy.spatial import cKDTree

from urbansg.sources.sim.layout import Street


@dataclass(frozen=True)
class KerbSlot:
    xy: np.ndarray
    yaw: float  # street direction
    side: float  # +1 left of the street direction, -1 right


def segments_of(streets: tuple[Street, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = np.concatenate([s.xy[:-1] for s in streets])
    b = np.concatenate([s.xy[1:] for s in streets])
    w = np.concatenate([np.full(len(s.xy) - 1, s.width) for s in streets])
    return a, b, w


def clearance(points: np.ndarray, streets: tuple[Street, ...]) -> np.ndarray:
    """Distance from each point to the nearest carriageway edge (negative: on a carriageway)."""
    a, b, w = segments_of(streets)
    out = np.full(len(points), np.inf)
    for i in range(0, len(points), 512):
        p = points[i:i + 512, None, :]
        ab = b - a
        t = np.clip(np.einsum("pkj,kj->pk", p - a, ab) / np.maximum(np.einsum("kj,kj->k", ab, ab), 1e-9), 0, 1)
        d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - w / 2
        out[i:i + 512] = d.min(1)
    return out


def inside_any(points: np.ndarray, footprints: tuple[np.ndarray, ...], pad: float = 0.5) -> np.ndarray:
    inside = np.zeros(len(points), bool)
    if len(points) == 0:
        return inside
    for fp in footprints:
        lo, hi = fp.min(0) - pad, fp.max(0) + pad
        near = np.all((points >= lo) & (points <= hi), axis=1)
        if near.any():
            inside[near] |= MplPath(fp).contains_points(points[near], radius=pad) | MplPath(fp).contains_points(points[near], radius=-pad)
    return inside


def kerb_slots(streets: tuple[Street, ...], spacing: float, offset_from_edge: float, rng: np.random.Generator,
               probability: float, classes: frozenset[str] | None = None) -> list[KerbSlot]:
    out = []
    for st in streets:
        if classes is not None and st.road_class not in classes:
            continue
        seg = np.diff(st.xy, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        for s in np.arange(rng.uniform(0, spacing), cum[-1], spacing):
            k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
            if seg_len[k] < 1e-6:
                continue
            t = seg[k] / seg_len[k]
            base = st.xy[k] + t * (s - cum[k])
            normal = np.array([-t[1], t[0]])
            for side in (1.0, -1.0):
                if rng.random() < probability:
                    xy = base + side * normal * (st.width / 2 + offset_from_edge)
                    out.append(KerbSlot(xy, float(np.arctan2(t[1], t[0])), side))
    return out


def filter_slots(slots: list[KerbSlot], streets, footprints, junction_xy: np.ndarray, taken: list[np.ndarray],
                 min_clearance: float, min_gap: float, junction_gap: float = 10.0) -> list[KerbSlot]:
    """Drop slots on another carriageway, inside a building, at a junction or on top of another object."""
    if not slots:
        return []
    pts = np.array([s.xy for s in slots])
    ok = clearance(pts, streets) >= min_clearance
    ok &= ~inside_any(pts, footprints)
    if len(junction_xy):
        ok &= cKDTree(junction_xy).query(pts)[0] > junction_gap
    kept = []
    tree = cKDTree(np.array(taken)) if taken else None
    for slot, good in zip(slots, ok):
        if not good:
            continue
        if tree is not None and tree.query(slot.xy)[0] < min_gap:
            continue
        if any(np.linalg.norm(slot.xy - k.xy) < min_gap for k in kept[-50:]):
            continue
        kept.append(slot)
    return kept
