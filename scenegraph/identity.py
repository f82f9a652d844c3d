"""Stable object identities across recomputation, and the diff as store events.

Old objects and new components are matched greedily by the largest shared set of observations
(ties: smaller old id, then the component with the smaller least member), one to one. Then:
- a matched pair keeps the old id: 'update' when its members changed, 'retransform' when only its
  geometry did, nothing otherwise;
- an unmatched old object that shares members is absorbed by the component holding most of them:
  'merge' (object_id = survivor, others = absorbed);
- an unmatched component that shares members gets a new id, split off the old object it shares most
  with: 'split' (object_id = source, others = new parts);
- an unmatched component sharing nothing: 'create'; an old object sharing nothing: 'delete'.
A regrouping of several objects into several components becomes merges plus splits.
Events map one to one to the store verbs (create_node, update_node, retransform_node, merge_nodes,
split_node, delete_node); the new geometry of every id they name is in ``FusionDiff.objects``.
"""
from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Callable

from urbansg.core.records import Box3
from scenegraph.boxes import GroundBox

EVENT_ORDER = ("merge", "split", "create", "update", "retransform", "delete")


@dataclass(frozen=True)
class FusedObject:
    object_id: int
    label: str
    box: GroundBox  # world frame
    members: frozenset  # observation ids
    n_keyframes: int
    confirmed: bool = True  # enough evidence to be believed (fusion: keyframes, existence, voted class)
    existence: float = 1.0  # noisy-or of the best detection score of each keyframe
    votes: tuple = ()  # (class, score-weighted vote) per class among the members

    @property
    def position(self) -> tuple[float, float, float]:
        return self.box.center

    @property
    def box3(self) -> Box3:
        return self.box.to_box3()


@dataclass(frozen=True)
class FusionEvent:
    kind: str  # one of EVENT_ORDER
    object_id: int  # subject; survivor of a merge; source of a split
    others: tuple[int, ...] = ()  # absorbed objects of a merge; new parts of a split


@dataclass(frozen=True)
class FusionDiff:
    events: tuple[FusionEvent, ...]
    objects: dict[int, FusedObject]  # new state of every created or changed object
    removed: tuple[int, ...]  # ids that no longer exist (absorbed or deleted)
    diagnostics: dict = field(default_factory=dict)

    def kinds(self) -> dict[str, int]:
        out: dict[str, int] = defaultdict(int)
        for e in self.events:
            out[e.kind] += 1
        return dict(out)


@dataclass(frozen=True)
class Resolution:
    events: tuple[FusionEvent, ...]
    current: tuple[FusedObject, ...]  # one per component
    changed: tuple[FusedObject, ...]
    removed: tuple[int, ...]


def same_geometry(a: GroundBox, b: GroundBox, tol: float) -> bool:
    d_yaw = abs((a.yaw - b.yaw + math.pi / 2) % math.pi - math.pi / 2)
    return (max(abs(p - q) for p, q in zip(a.center + a.size, b.center + b.size)) <= tol
            and d_yaw * max(a.xy_radius(), 1.0) <= tol)


def _greedy_match(old: dict[int, FusedObject], comps: list[frozenset]) -> tuple[dict, dict]:
    owner = {o: oid for oid, obj in old.items() for o in obj.members}
    shared: dict[tuple[int, int], int] = defaultdict(int)
    for ci, comp in enumerate(comps):
        for o in comp:
            if o in owner:
                shared[(owner[o], ci)] += 1
    least = [min(c) for c in comps]
    match_of_comp: dict[int, int] = {}
    taken: set[int] = set()
    for (oid, ci), _ in sorted(shared.items(), key=lambda kv: (-kv[1], kv[0][0], least[kv[0][1]])):
        if oid not in taken and ci not in match_of_comp:
            match_of_comp[ci] = oid
            taken.add(oid)
    return match_of_comp, shared


def resolve_identities(old: dict[int, FusedObject], comps: list[frozenset], geometry: dict[frozenset, GroundBox],
                       label_of: Callable, keyframes_of: Callable, take_id: Callable[[], int],
                       tol: float, evidence_of: Callable | None = None) -> Resolution:
    comps = sorted(comps, key=min)  # new ids in a deterministic order
    match_of_comp, shared = _greedy_match(old, comps)
    ids = [match_of_comp.get(ci) for ci in range(len(comps))]
    for ci in range(len(comps)):
        if ids[ci] is None:
            ids[ci] = take_id()
    matched_olds = set(match_of_comp.values())
    absorbed_by: dict[int, list[int]] = defaultdict(list)
    deleted = []
    for oid in sorted(old):
        if oid in matched_olds:
            continue
        mine = [(n, ci) for (o, ci), n in shared.items() if o == oid]
        if not mine:
            deleted.append(oid)
            continue
        best = min(mine, key=lambda nc: (-nc[0], min(comps[nc[1]])))[1]
        absorbed_by[ids[best]].append(oid)
    parts_of: dict[int, list[int]] = defaultdict(list)
    created = []
    for ci in range(len(comps)):
        if ci in match_of_comp:
            continue
        mine = [(n, o) for (o, c), n in shared.items() if c == ci]
        if mine:
            parts_of[min(mine, key=lambda no: (-no[0], no[1]))[1]].append(ids[ci])
        else:
            created.append(ids[ci])
    current, changed, events = [], [], []
    for ci, comp in enumerate(comps):
        obj = FusedObject(ids[ci], label_of(comp), geometry[comp], comp, keyframes_of(comp),
                          **(evidence_of(comp) if evidence_of else {}))
        current.append(obj)
        prev = old.get(ids[ci])
        if prev is None or obj.object_id in absorbed_by or obj.object_id in parts_of:
            changed.append(obj)
        elif prev.members != comp or (prev.label, prev.confirmed, prev.existence) != (obj.label, obj.confirmed,
                                                                                      obj.existence):
            changed.append(obj)
            events.append(FusionEvent("update", obj.object_id))
        elif not same_geometry(prev.box, obj.box, tol):
            changed.append(obj)
            events.append(FusionEvent("retransform", obj.object_id))
    events += [FusionEvent("merge", s, tuple(sorted(a))) for s, a in absorbed_by.items()]
    events += [FusionEvent("split", s, tuple(sorted(p))) for s, p in parts_of.items()]
    events += [FusionEvent("create", i) for i in created]
    events += [FusionEvent("delete", i) for i in deleted]
    # within a kind by the least observation id of the subject, not by its id: ids are the fusion state's own and
    # a builder restarted from the store numbers its objects afresh, observation ids are the store's
    least = {ids[ci]: min(comp) for ci, comp in enumerate(comps)} | {oid: min(old[oid].members) for oid in deleted}
    events.sort(key=lambda e: (EVENT_ORDER.index(e.kind), least[e.object_id], e.object_id))
    removed = tuple(sorted([*deleted, *(a for group in absorbed_by.values() for a in group)]))
    return Resolution(tuple(events), tuple(current), tuple(changed), removed)
