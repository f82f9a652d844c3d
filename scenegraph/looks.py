"""Which keyframes could have seen a place: the negative evidence of static fusion (``scenegraph.fusion``).

A keyframe *looks at* a world point when it lies in the same map, the point is within a radius of the keyframe in
the ground plane (``radius_m``, or more for an object that was only seen from farther away: ``scenegraph.fusion``), and the point's bearing in the keyframe frame falls in a bearing sector that the keyframe's
agent's cameras are known to cover. Coverage is learnt from the observations themselves: an agent covers a
sector (one of ``bins`` equal sectors around the vehicle) once any of its static observations has its box centre
there (a detection is projected onto LiDAR points inside a camera's view, so it proves that the view reaches that
bearing). A surround rig covers every sector; a single forward camera only the ones ahead, so a keyframe that has
passed an object is not counted as having missed it. Occlusion is not modelled: the radius keeps to the street
being driven.

The agent of a keyframe key ``(agent_id, seq)`` is its first element; any other key is its own agent.
"""
from __future__ import annotations

import math
from collections import Counter, defaultdict
from typing import Hashable, Iterable

import numpy as np


def agent_of(key: Hashable) -> Hashable:
    return key[0] if isinstance(key, tuple) and key else key


def bearing_bin(x: float, y: float, bins: int) -> int:
    """The sector of a direction (x, y) in a keyframe frame: ``bins`` equal sectors, the first starting at -pi."""
    return min(int((math.atan2(y, x) + math.pi) / (2 * math.pi) * bins), bins - 1)


class LookIndex:
    """Keyframe places (map, ground-plane position, pose) on a grid of ``radius_m`` cells, and each agent's
    covered bearing sectors."""

    def __init__(self, radius_m: float, bins: int) -> None:
        self.radius, self.bins = float(radius_m), int(bins)
        self._cells: dict[tuple, set] = defaultdict(set)
        self._place: dict[Hashable, tuple] = {}  # keyframe -> (map, cell, T_world_keyframe)
        self._sectors: dict[Hashable, Counter] = defaultdict(Counter)  # agent -> sector -> observations there

    def cell(self, map_id: Hashable, x: float, y: float) -> tuple:
        return (map_id, math.floor(x / self.radius), math.floor(y / self.radius))

    def place(self, key: Hashable, T_world_keyframe: np.ndarray, map_id: Hashable) -> list[tuple]:
        """Put (or move) a keyframe; returns the (map, x, y) places whose looks changed: where it was and where
        it is now."""
        changed = []
        old = self._place.pop(key, None)
        if old is not None:
            self._cells[old[1]].discard(key)
            if not self._cells[old[1]]:
                del self._cells[old[1]]
            changed.append((old[0], float(old[2][0, 3]), float(old[2][1, 3])))
        x, y = float(T_world_keyframe[0, 3]), float(T_world_keyframe[1, 3])
        c = self.cell(map_id, x, y)
        self._cells[c].add(key)
        self._place[key] = (map_id, c, T_world_keyframe)
        changed.append((map_id, x, y))
        return changed

    def add_sightings(self, key: Hashable, centres_keyframe: Iterable) -> bool:
        """Observation box centres (keyframe frame) of a keyframe; True when its agent covers a new sector."""
        sectors, grew = self._sectors[agent_of(key)], False
        for c in centres_keyframe:
            s = bearing_bin(float(c[0]), float(c[1]), self.bins)
            grew |= sectors[s] == 0
            sectors[s] += 1
        return grew

    def remove_sightings(self, key: Hashable, centres_keyframe: Iterable) -> bool:
        """The inverse of ``add_sightings``; True when its agent no longer covers a sector it covered."""
        sectors, shrank = self._sectors[agent_of(key)], False
        for c in centres_keyframe:
            s = bearing_bin(float(c[0]), float(c[1]), self.bins)
            sectors[s] -= 1
            if sectors[s] <= 0:
                del sectors[s]
                shrank = True
        return shrank

    def cells_within(self, map_id: Hashable, x: float, y: float, radius: float) -> list[tuple]:
        """The grid cells that a disc of ``radius`` around (x, y) touches."""
        c = self.radius
        return [(map_id, i, j) for i in range(math.floor((x - radius) / c), math.floor((x + radius) / c) + 1)
                for j in range(math.floor((y - radius) / c), math.floor((y + radius) / c) + 1)]

    def looking(self, map_id: Hashable, point_world, radius: float | None = None) -> set:
        """The keyframes that look at ``point_world`` (x, y, z) in map ``map_id`` from within ``radius`` (default:
        the index's)."""
        p = np.asarray(point_world, dtype=np.float64)[:3]
        radius = self.radius if radius is None else float(radius)
        out = set()
        for cell in self.cells_within(map_id, p[0], p[1], radius):
            for key in self._cells.get(cell, ()):
                T = self._place[key][2]
                d = p - T[:3, 3]
                if math.hypot(d[0], d[1]) > radius:
                    continue
                local = T[:3, :3].T @ d
                if self._sectors.get(agent_of(key), {}).get(bearing_bin(local[0], local[1], self.bins), 0) > 0:
                    out.add(key)
        return out
