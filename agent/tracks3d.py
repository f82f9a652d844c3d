"""One 3-D track per object across the agent's cameras and across 2-D identity switches.

The 2-D tracker (``agent.tracking``) runs per camera, so a parked car that the vehicle drives past is three tracks
(front, side, rear camera), and a 2-D identity switch starts yet another (docs/RESULTS.md, "One track per object
across cameras"). Here every 2-D track is bound to a 3-D track in the odometry frame:
- a 2-D track already bound keeps its 3-D track while that is alive and the new position lies within ``rebind_m``
  + ``max_speed_mps`` x the time since its last update of its prediction (else the 2-D track jumped to another object:
  it is bound anew; a far, sparsely seen mover may be unseen for half a second), whatever its label says in
  this frame (the detector's label of one box flickers between confusable classes; the server votes a track's label);
- an unbound 2-D track joins the nearest live 3-D track of its class (the most frequent of its sightings) whose
  predicted position is within ``gate_m`` (constant velocity: the least-squares slope of its positions over the last
  ``velocity_window_s``, zero over less than half of it), one 2-D track per camera and 3-D track per frame (two boxes
  in one image are two objects); pairs are taken nearest first, ties by track id;
- else it joins a 3-D track that another camera's view of this frame started within ``gate_m``, or starts one.
A 3-D track not updated for ``max_age_s`` ends; it is reported from its ``min_hits``-th frame on (its first
sightings are not sent: a single one is mostly a box whose points landed on something far behind the object).
The position of a 3-D track is the mean of its observations in the frame. Plain numpy: no grpc, no SQL.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from urbansg.core.agent_config import Tracking3DConfig


@dataclass
class _Track:
    track_id: int
    kind: str
    position: np.ndarray  # (3,) odometry frame, at ``stamp``
    stamp: float
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    history: list = field(default_factory=list)  # (stamp, position) of the last updates
    kinds: Counter = field(default_factory=Counter)  # sightings per class; ``kind`` is the most frequent
    frames: int = 0  # frames with a sighting

    def predicted(self, stamp: float) -> np.ndarray:
        return self.position + self.velocity * (stamp - self.stamp)


@dataclass(frozen=True)
class Sighting2D:
    camera_id: str
    track_id: int  # the 2-D tracker's id in that camera
    kind: str  # canonical class
    position: np.ndarray  # (3,) odometry frame


class Tracker3D:
    def __init__(self, config: Tracking3DConfig = Tracking3DConfig()) -> None:
        self.config = config
        self._tracks: dict[int, _Track] = {}
        self._bound: dict[tuple[str, int], int] = {}  # (camera, 2-D id) -> 3-D id
        self._next = 1

    def update(self, stamp: float, sightings: list[Sighting2D]) -> list[int | None]:
        """The 3-D track id of each sighting of one frame (in their order); None while its track has been seen in
        fewer than ``min_hits`` frames (a 2-D box whose points land once on a wall far behind the object)."""
        c = self.config
        self._expire(stamp)
        out: list[int | None] = [None] * len(sightings)
        taken: set[tuple[str, int]] = set()  # (camera, 3-D id) pairs used in this frame
        for i, s in enumerate(sightings):
            tid = self._bound.get((s.camera_id, s.track_id))
            t = self._tracks.get(tid) if tid is not None else None
            reach = c.rebind_m + c.max_speed_mps * (stamp - t.stamp) if t is not None else 0.0
            if t is not None and np.linalg.norm((s.position - t.predicted(stamp))[:2]) <= reach:
                out[i] = tid
                taken.add((s.camera_id, tid))
        pairs = []
        for i, s in enumerate(sightings):
            if out[i] is not None:
                continue
            for tid, t in self._tracks.items():
                if t.kind != s.kind:
                    continue
                d = float(np.linalg.norm((s.position - t.predicted(stamp))[:2]))
                if d <= c.gate_m:
                    pairs.append((d, tid, i))
        for d, tid, i in sorted(pairs):
            s = sightings[i]
            if out[i] is None and (s.camera_id, tid) not in taken:
                out[i] = tid
                taken.add((s.camera_id, tid))
        started: list[int] = []
        for i in sorted((i for i in range(len(sightings)) if out[i] is None),
                        key=lambda i: (sightings[i].camera_id, sightings[i].track_id)):
            s = sightings[i]
            near = [(float(np.linalg.norm((s.position - self._tracks[tid].position)[:2])), tid) for tid in started
                    if self._tracks[tid].kind == s.kind and (s.camera_id, tid) not in taken]
            near = [(d, tid) for d, tid in near if d <= c.gate_m]
            out[i] = min(near)[1] if near else self._start(s, stamp)
            if not near:
                started.append(out[i])
            taken.add((s.camera_id, out[i]))
        for i, s in enumerate(sightings):
            self._bound[(s.camera_id, s.track_id)] = out[i]
        self._move(stamp, sightings, out)
        return [int(t) if self._tracks[t].frames >= c.min_hits else None for t in out]

    def _start(self, s: Sighting2D, stamp: float) -> int:
        tid, self._next = self._next, self._next + 1
        self._tracks[tid] = _Track(tid, s.kind, np.asarray(s.position, float).copy(), stamp)
        return tid

    def _move(self, stamp: float, sightings: list[Sighting2D], ids: list[int]) -> None:
        seen: dict[int, list[np.ndarray]] = {}
        for s, tid in zip(sightings, ids):
            seen.setdefault(tid, []).append(np.asarray(s.position, float))
            kinds = self._tracks[tid].kinds
            kinds[s.kind] += 1
            self._tracks[tid].kind = min(kinds, key=lambda k: (-kinds[k], k))
        c = self.config
        for tid, positions in seen.items():
            t = self._tracks[tid]
            t.position, t.stamp, t.frames = np.mean(positions, axis=0), stamp, t.frames + 1
            t.history = [(ts, p) for ts, p in t.history if stamp - ts <= c.velocity_window_s] + [(stamp, t.position)]
            t.velocity = _slope(t.history, c.velocity_window_s / 2)

    def _expire(self, stamp: float) -> None:
        gone = {tid for tid, t in self._tracks.items() if stamp - t.stamp > self.config.max_age_s}
        for tid in gone:
            del self._tracks[tid]
        if gone:
            self._bound = {k: v for k, v in self._bound.items() if v not in gone}


def _slope(history: list, min_span_s: float) -> np.ndarray:
    """Least-squares velocity of (stamp, position) pairs; zero over less than ``min_span_s`` (a partial view moves a
    parked car's centroid by a metre between frames: over 0.1 s that would be 10 m/s)."""
    t = np.array([ts for ts, _ in history])
    if len(t) < 2 or t[-1] - t[0] < min_span_s:
        return np.zeros(3)
    p = np.array([q for _, q in history])
    dt = t - t.mean()
    return (dt[:, None] * (p - p.mean(axis=0))).sum(axis=0) / float((dt * dt).sum())
