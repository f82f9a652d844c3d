"""The order of a revision's events does not depend on how the fusion state numbered its objects (a builder
restarted from the store numbers them afresh): within a kind, by the least observation id of the subject."""
from __future__ import annotations

from scenegraph.boxes import GroundBox
from scenegraph.identity import FusedObject, resolve_identities


def _resolve(numbering: dict[str, int]):
    """Old objects a, b (to merge: {1, 2} + {3}) and c, d (to merge: {10} + {11, 12}), and e ({20}) whose
    observation is gone; ``numbering`` gives each old object's id."""
    box = GroundBox((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 0.0)
    members = {"a": {1, 2}, "b": {3}, "c": {10}, "d": {11, 12}, "e": {20}}
    old = {numbering[k]: FusedObject(numbering[k], "tree", box, frozenset(m), len(m)) for k, m in members.items()}
    comps = [frozenset({10, 11, 12}), frozenset({1, 2, 3}), frozenset({30})]
    fresh = iter(range(1000, 2000))
    res = resolve_identities(old, comps, {c: box for c in comps}, lambda c: "tree", len, lambda: next(fresh), 1e-4)
    name = {v: k for k, v in numbering.items()}
    return [(e.kind, name.get(e.object_id, "new")) for e in res.events]


def test_events_of_a_kind_come_in_the_order_of_their_least_observation():
    forward = _resolve({"a": 1, "b": 2, "c": 3, "d": 4, "e": 5})
    backward = _resolve({"a": 9, "b": 8, "c": 7, "d": 6, "e": 5})
    assert forward == backward == [("merge", "a"), ("merge", "d"), ("create", "new"), ("delete", "e")]
