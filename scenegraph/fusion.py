"""Static object fusion: observations whose world boxes overlap (or, same class, whose centres are close)
become one object; its class is voted, its box fitted to all its points, and it is believed (``confirmed``)
only on enough evidence.

Definition (independent of observation order): the link graph has an edge between two observations of one
map (``maps``: keyframes whose relative pose is known; keyframes of maps not yet joined are in frames unknown to
each other, so their observations never link) and the same canonical class when overlap volume / smaller box
volume >= ``overlap_threshold``, their ground-plane centres are within the class's ``link_distance_m`` or their
footprints within its ``link_gap_m`` (off by default), and between two classes of one ``confusable`` group when
the overlap is >= ``cross_class_overlap`` of the smaller box (boxes in the world through their keyframe's current pose; see ``scenegraph.boxes``). Objects = connected components of that graph (chains are allowed:
A-B and B-C linked make one object even if A and C do not). Per object: class = score-weighted vote; box =
box of all members' world points (``box_from_world_points``; without points ``fuse_boxes``, medians);
existence = noisy-or of each keyframe's best score; confirmed = output class, >= ``min_keyframes``
keyframes, existence >= ``min_existence``, a footprint the class allows, and negative evidence: its keyframes are at
least ``min_detection_ratio`` of the keyframes that could have seen it (``scenegraph.looks``: same map, within
``look_distance_m`` of its centre or nearer than the nearest keyframe that saw it, in a bearing its agent's cameras
cover; its own keyframes always count). A false detection that one view in ten repeats gathers views as agents are
added, but not the ratio. Unconfirmed objects are kept.

Incremental: a spatial hash grid (cells of ``grid_cell_m`` in x-y, per class) gives overlap candidates.
When keyframes move, only their observations are re-placed, and only the components that contained
them or that they now touch are recomputed: the cost scales with what moved, not with the map.
Object identities are kept by ``scenegraph.identity`` (largest shared set of observations) and every
change is reported as events the store can record (create, update, retransform, merge, split, delete).
"""
from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Hashable, Iterable, Mapping

import numpy as np

from urbansg.core.records import Box3
from scenegraph.boxes import (GroundBox, box_from_world_points, box_in_world, footprint_gap, fuse_boxes,
                              overlap_ratio, rectangle_heading)
from urbansg.core.scenegraph_config import FusionParams
from scenegraph.identity import FusedObject, FusionDiff, resolve_identities
from scenegraph.looks import LookIndex
from urbansg.core.errors import ValidationError


@dataclass(frozen=True)
class StaticObservation:
    """One detection of a static object. ``obs_id`` values must be unique and mutually sortable."""

    obs_id: Hashable
    label: str  # canonical class (scenegraph.labels)
    box: Box3  # in the keyframe frame
    keyframe: Hashable  # e.g. (agent_id, seq)
    score: float = 1.0  # detector confidence: weighs the class vote and the existence score
    points: np.ndarray | None = field(default=None, compare=False, repr=False)  # (N, >=3) keyframe frame, optional


@dataclass
class _Stats:
    overlap_tests: int = 0
    moved_observations: int = 0
    recomputed_observations: int = 0
    extra: dict = field(default_factory=dict)


def _check_pose(key, T) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValidationError(f"poses[{key!r}]", "T_world_keyframe must be a finite 4x4 array")
    return T


class FusionState:
    """The static object layer, kept current under new observations and pose revisions."""

    def __init__(self, params: FusionParams = FusionParams(), first_object_id: int = 1) -> None:
        self.params = params
        self._obs: dict[Hashable, StaticObservation] = {}
        self._world: dict[Hashable, GroundBox] = {}
        self._world_points: dict[Hashable, np.ndarray] = {}
        self._geometry_of: dict[frozenset, GroundBox] = {}
        self._accepted = set(params.fused_classes)
        self._reach = {c: params.link_distance(c) for c in self._accepted}
        self._gap = {c: params.link_gap(c) for c in self._accepted}
        self._group = {c: params.group_of(c) for c in self._accepted}
        self._group_reach: dict[str, float] = defaultdict(float)
        for c in self._accepted:
            g = self._group[c]
            self._group_reach[g] = max(self._group_reach[g], self._reach[c], self._gap[c])
        self._by_keyframe: dict[Hashable, set] = defaultdict(set)
        self._poses: dict[Hashable, np.ndarray] = {}
        self._map_of: dict[Hashable, Hashable] = {}  # keyframe -> map (absent: the one default map)
        self._grid: dict[tuple, set] = defaultdict(set)
        self._cells: dict[Hashable, list[tuple]] = {}
        self._adj: dict[Hashable, set] = {}
        self._object_of: dict[Hashable, int] = {}
        self._objects: dict[int, FusedObject] = {}
        self._next_id = [first_object_id]
        # negative evidence: keyframe places, and objects by place (a keyframe that moves changes their looks)
        self._looks = LookIndex(params.look_distance_m, params.bearing_sectors) if params.min_detection_ratio > 0 else None
        self._object_cells: dict[tuple, set] = defaultdict(set)  # grid cell -> objects whose look disc touches it
        self._object_disc: dict[int, tuple] = {}  # object -> (cells, centre x, y, look radius)
        self._stale: set[int] = set()  # objects whose looks changed since their evidence was computed

    # -- queries -------------------------------------------------------------------------------
    @property
    def objects(self) -> Mapping[int, FusedObject]:
        return dict(self._objects)

    def object_of(self, obs_id: Hashable) -> int | None:
        return self._object_of.get(obs_id)

    def world_box(self, obs_id: Hashable) -> GroundBox:
        return self._world[obs_id]

    def __len__(self) -> int:
        return len(self._objects)

    # -- verbs ---------------------------------------------------------------------------------
    def set_poses(self, poses: Mapping[Hashable, np.ndarray]) -> None:
        """Poses of keyframes that have no observations yet (no diff: nothing moves)."""
        for key, T in poses.items():
            if self._by_keyframe.get(key):
                raise ValidationError(f"poses[{key!r}]", "keyframe has observations; use apply_poses")
            self._poses[key] = _check_pose(key, T)
            self._keyframe_placed(key)

    def add_observations(self, observations: Iterable[StaticObservation],
                         poses: Mapping[Hashable, np.ndarray] | None = None) -> FusionDiff:
        """Insert observations (classes outside ``params.classes`` are ignored); ``poses`` may give the
        poses of new keyframes. Returns the events of the objects they create, grow or merge."""
        for key, T in (poses or {}).items():
            if key in self._poses and self._by_keyframe.get(key) and not np.array_equal(self._poses[key], T):
                raise ValidationError(f"poses[{key!r}]", "keyframe already placed; move it with apply_poses")
            self._poses[key] = _check_pose(key, T)
            self._keyframe_placed(key)
        fresh, ignored = [], 0
        for i, ob in enumerate(observations):
            if ob.label not in self._accepted:
                ignored += 1
                continue
            if ob.obs_id in self._obs:
                raise ValidationError(f"observations[{i}].obs_id", f"{ob.obs_id!r} is already stored")
            if ob.keyframe not in self._poses:
                raise ValidationError(f"observations[{i}].keyframe", f"no pose for keyframe {ob.keyframe!r}")
            fresh.append(ob)
        if len({ob.obs_id for ob in fresh}) != len(fresh):
            raise ValidationError("observations", "obs_id values repeat within the batch")
        for ob in fresh:
            self._obs[ob.obs_id] = ob
            self._by_keyframe[ob.keyframe].add(ob.obs_id)
            self._adj[ob.obs_id] = set()
        self._sightings(fresh, add=True)
        stats = _Stats(extra={"ignored_observations": ignored})
        touched = self._place([ob.obs_id for ob in fresh], stats)
        return self._recompute(touched | self._take_stale(), set(), stats, cause="observations")

    def assign_maps(self, maps: Mapping[Hashable, Hashable]) -> None:
        """The map of keyframes that have no observations yet (no diff: nothing moves)."""
        for key, m in maps.items():
            if self._by_keyframe.get(key) and self._map_of.get(key) != m:
                raise ValidationError(f"maps[{key!r}]", "keyframe has observations; use apply_poses")
            self._map_of[key] = m
            self._keyframe_placed(key)

    def apply_poses(self, changed: Mapping[Hashable, np.ndarray],
                    maps: Mapping[Hashable, Hashable] | None = None) -> FusionDiff:
        """A pose revision: re-transform the observations of the keyframes whose pose changed (or whose map
        did: ``maps``, when maps joined), then split components that fell apart and merge those that now
        overlap."""
        moved_keys: list = []
        for key, T in changed.items():
            T = _check_pose(key, T)
            if key in self._poses and np.array_equal(self._poses[key], T):
                continue
            self._poses[key] = T
            moved_keys.append(key)
        for key, m in (maps or {}).items():
            if self._map_of.get(key) != m:
                self._map_of[key] = m
                moved_keys.append(key)
        for key in dict.fromkeys(moved_keys):
            self._keyframe_placed(key)
        moved = [o for key in dict.fromkeys(moved_keys) for o in self._by_keyframe.get(key, ())]
        stats = _Stats(moved_observations=len(moved))
        former = self._unplace(moved)
        touched = self._place(moved, stats) | former
        return self._recompute(touched | self._take_stale(), set(), stats, cause="poses")

    def remove_observations(self, obs_ids: Iterable[Hashable]) -> FusionDiff:
        gone = [o for o in obs_ids if o in self._obs]
        former = self._unplace(gone)
        self._sightings([self._obs[o] for o in gone], add=False)
        for o in gone:
            ob = self._obs.pop(o)
            self._by_keyframe[ob.keyframe].discard(o)
            del self._adj[o], self._world[o]
            self._world_points.pop(o, None)
        return self._recompute(former | set(gone) | self._take_stale(), set(gone), _Stats(), cause="removal")

    # -- internals -----------------------------------------------------------------------------
    def _keyframe_placed(self, key: Hashable) -> None:
        """A keyframe got a pose or map: the objects near where it was and where it is now have other looks."""
        if self._looks is None or key not in self._poses:
            return
        for map_id, x, y in self._looks.place(key, self._poses[key], self._map_of.get(key)):
            for oid in self._object_cells.get(self._looks.cell(map_id, x, y), ()):
                _, cx, cy, r = self._object_disc[oid]
                if math.hypot(cx - x, cy - y) <= r:
                    self._stale.add(oid)

    def _sightings(self, observations: list, add: bool) -> None:
        """Bearing coverage of the observations' agents; when it changes, every object's looks may change."""
        if self._looks is None:
            return
        by_keyframe: dict = defaultdict(list)
        for ob in observations:
            by_keyframe[ob.keyframe].append(ob.box.center)
        verb = self._looks.add_sightings if add else self._looks.remove_sightings
        changed = [verb(key, centres) for key, centres in by_keyframe.items()]  # every keyframe counted, then any
        if any(changed):
            self._stale |= set(self._objects)

    def _take_stale(self) -> set:
        """The observations of stale objects (recomputed with what a change touched), and no stale objects left."""
        members = {o for oid in self._stale if oid in self._objects for o in self._objects[oid].members}
        self._stale = set()
        return members

    def _index_objects(self, removed_ids, current) -> None:
        """Objects by the grid cells their look disc touches (a keyframe placed there changes their looks)."""
        for oid in removed_ids:
            for cell in self._object_disc.pop(oid, ((),))[0]:
                self._object_cells[cell].discard(oid)
                if not self._object_cells[cell]:
                    del self._object_cells[cell]
        if self._looks is None:
            return
        for obj in current:
            keyframes = {self._obs[o].keyframe for o in obj.members}
            c, r = obj.box.center, self._look_radius(keyframes, obj.box)
            cells = self._looks.cells_within(self._map_of.get(next(iter(keyframes))), c[0], c[1], r)
            self._object_disc[obj.object_id] = (cells, c[0], c[1], r)
            for cell in cells:
                self._object_cells[cell].add(obj.object_id)

    def _cells_of(self, label: str, g: GroundBox, map_id: Hashable) -> list[tuple]:
        """Grid cells per map and association group; covering radius + half the group's longest link distance or
        gap, so two observations whose centres (or footprints) are within it always share a cell."""
        group = self._group[label]
        cell, r = self.params.grid_cell_m, g.xy_radius() + self._group_reach[group] / 2
        x, y = g.center[0], g.center[1]
        return [(map_id, group, i, j) for i in range(math.floor((x - r) / cell), math.floor((x + r) / cell) + 1)
                for j in range(math.floor((y - r) / cell), math.floor((y + r) / cell) + 1)]

    def _linked(self, a: StaticObservation, g: GroundBox, b: StaticObservation, h: GroundBox,
                stats: _Stats) -> bool:
        """The association rule (symmetric, so components do not depend on order): same class: the boxes
        overlap (>= overlap_threshold of the smaller), the ground-plane centres are within the class's link
        distance, or the footprints are within its link gap (partial views of one object stay linked when a
        pose revision moves one of them a little); different classes of one confusable group: >=
        cross_class_overlap of the smaller box."""
        if self._group[a.label] != self._group[b.label]:
            return False
        d = math.hypot(h.center[0] - g.center[0], h.center[1] - g.center[1])
        same = a.label == b.label
        if same and d <= self._reach[a.label]:
            return True
        gap = self._gap[a.label] if same else 0.0
        if d > g.xy_radius() + h.xy_radius() + gap:
            return False  # footprints' circumscribed circles are further apart than the gap (exact, and cheap)
        stats.overlap_tests += 1
        ratio = overlap_ratio(g, h)
        if not same:
            return ratio >= self.params.cross_class_overlap
        return ratio >= self.params.overlap_threshold or (gap > 0 and footprint_gap(g, h) <= gap)

    def _place(self, obs_ids: list, stats: _Stats) -> set:
        """World boxes, grid cells and overlap edges of ``obs_ids``; returns them and their new neighbours."""
        touched = set(obs_ids)
        for o in obs_ids:
            ob = self._obs[o]
            T = self._poses[ob.keyframe]
            g = box_in_world(ob.box, T, self.params.min_extent_m)
            self._world[o] = g
            if ob.points is not None and len(ob.points) and self.params.box_from_points:
                self._world_points[o] = _thinned(ob.points, self.params.max_points_per_observation) @ T[:3, :3].T + T[:3, 3]
            cells = self._cells_of(ob.label, g, self._map_of.get(ob.keyframe))
            self._cells[o] = cells
            candidates = set().union(*(self._grid[c] for c in cells))
            for c in cells:
                self._grid[c].add(o)
            for other in candidates:
                if self._linked(ob, g, self._obs[other], self._world[other], stats):
                    self._adj[o].add(other)
                    self._adj[other].add(o)
                    touched.add(other)
        return touched

    def _unplace(self, obs_ids: list) -> set:
        """Take observations out of the grid and the overlap graph; returns their former neighbours."""
        former = set()
        for o in obs_ids:
            for c in self._cells.pop(o, ()):
                self._grid[c].discard(o)
                if not self._grid[c]:
                    del self._grid[c]
            for other in self._adj[o]:
                self._adj[other].discard(o)
                former.add(other)
            self._adj[o] = set()
        return former

    def _components(self, seeds: set) -> list[frozenset]:
        seen: set = set()
        comps = []
        for start in seeds:
            if start in seen:
                continue
            comp, stack = {start}, [start]
            while stack:
                for nxt in self._adj[stack.pop()]:
                    if nxt not in comp:
                        comp.add(nxt)
                        stack.append(nxt)
            seen |= comp
            comps.append(frozenset(comp))
        return comps

    def _recompute(self, touched: set, removed: set, stats: _Stats, cause: str) -> FusionDiff:
        old_ids = {self._object_of[o] for o in touched if o in self._object_of}
        seeds = {o for oid in old_ids for o in self._objects[oid].members} | touched
        seeds -= removed
        comps = self._components(seeds)
        stats.recomputed_observations = sum(len(c) for c in comps)
        geometry = {c: self._geometry(c) for c in comps}
        self._geometry_of = geometry  # for _evidence (the same member sets, computed once)
        old = {oid: self._objects[oid] for oid in old_ids}
        diff = resolve_identities(old, comps, geometry, self._label_of, self._keyframes_of, self._take_id,
                                  self.params.geometry_tolerance_m, self._evidence)
        for oid in old_ids:
            del self._objects[oid]
        for o in removed:
            self._object_of.pop(o, None)
        for obj in diff.current:
            self._objects[obj.object_id] = obj
            for o in obj.members:
                self._object_of[o] = obj.object_id
        self._index_objects(old_ids, diff.current)
        diagnostics = {"cause": cause, "overlap_tests": stats.overlap_tests,
                       "moved_observations": stats.moved_observations,
                       "recomputed_observations": stats.recomputed_observations,
                       "components": len(comps), "objects_total": len(self._objects), **stats.extra}
        return FusionDiff(diff.events, {o.object_id: o for o in diff.changed}, diff.removed, diagnostics)

    def _geometry(self, members: frozenset) -> GroundBox:
        """Box of every member's points when they carry points (box corners stand in for members without);
        else the robust fusion of the member boxes."""
        order = sorted(members)
        if not any(o in self._world_points for o in order):
            return fuse_boxes([self._world[o] for o in order])
        clouds = [self._world_points[o] if o in self._world_points else _corners(self._world[o]) for o in order]
        # heading: the members' box headings (robust; one view with a stray cluster turns a minimum-area
        # rectangle of the union, not the mean); extents: every point
        yaw = rectangle_heading([self._world[o] for o in order])
        return box_from_world_points(np.concatenate(clouds), self.params.min_extent_m, self.params.point_trim_fraction,
                                     yaw)

    def _votes(self, members: frozenset) -> dict[str, float]:
        """Score-weighted class votes (sums over sorted scores: the same floats for any order)."""
        scores: dict[str, list[float]] = defaultdict(list)
        for o in members:
            scores[self._obs[o].label].append(float(self._obs[o].score))
        return {c: math.fsum(sorted(v)) for c, v in sorted(scores.items())}

    def _label_of(self, members: frozenset) -> str:
        votes = self._votes(members)
        return min(votes, key=lambda c: (-votes[c], c))  # most weight; ties: alphabetical

    def _evidence(self, members: frozenset) -> dict:
        """Existence score = 1 - prod over keyframes of (1 - best score in that keyframe) (independent
        detections; repeated detections in one keyframe are not independent evidence); confirmed when the
        voted class is an output class, seen from >= min_keyframes keyframes, existence >= min_existence, and the
        fused footprint is not longer, nor thinner, than the class allows (``max_footprint_m``, ``min_footprint_m``: a
        wall is not a tree), and enough of the keyframes that could have seen it did (``min_detection_ratio``)."""
        best: dict = {}
        for o in members:
            ob = self._obs[o]
            best[ob.keyframe] = max(best.get(ob.keyframe, 0.0), min(max(float(ob.score), 0.0), 1.0))
        miss = 1.0
        for s in sorted(best.values()):
            miss *= 1.0 - s
        existence = 1.0 - miss
        label = self._label_of(members)
        box = self._geometry_of[members] if members in self._geometry_of else self._geometry(members)
        sides = box.size[:2]
        plausible = self.params.min_footprint(label) <= min(sides) and max(sides) <= self.params.max_footprint(label)
        confirmed = (label in self.params.classes and len(best) >= self.params.min_keyframes
                     and existence >= self.params.min_existence and plausible
                     and self._detection_ratio(set(best), box) >= self.params.min_detection_ratio)
        return {"confirmed": confirmed, "existence": round(existence, 6),
                "votes": tuple((c, round(w, 6)) for c, w in self._votes(members).items())}

    def _look_radius(self, keyframes: set, box: GroundBox) -> float:
        """``look_distance_m``, or the distance of the nearest keyframe that saw the object when that is farther: a
        keyframe nearer than one that saw it could have seen it too."""
        c = box.center
        nearest = min(math.hypot(self._poses[k][0, 3] - c[0], self._poses[k][1, 3] - c[1]) for k in keyframes)
        return max(self.params.look_distance_m, nearest)

    def _detection_ratio(self, keyframes: set, box: GroundBox) -> float:
        """Keyframes that saw the object / keyframes that could have (its own and those that look at its centre)."""
        if self._looks is None or not keyframes:
            return 1.0
        map_id = self._map_of.get(next(iter(keyframes)))
        looks = self._looks.looking(map_id, box.center, self._look_radius(keyframes, box))
        return len(keyframes) / len(keyframes | looks)

    def _keyframes_of(self, members: frozenset) -> int:
        return len({self._obs[o].keyframe for o in members})

    def _take_id(self) -> int:
        self._next_id[0] += 1
        return self._next_id[0] - 1


def _thinned(points, limit: int) -> np.ndarray:
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    if len(xyz) > limit > 0:
        xyz = xyz[np.linspace(0, len(xyz) - 1, limit).round().astype(int)]
    return xyz


def _corners(g: GroundBox) -> np.ndarray:
    z0, z1 = g.z_range()
    return np.array([(x, y, z) for x, y in g.corners for z in (z0, z1)], dtype=np.float64)
