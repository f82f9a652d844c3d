"""The one vocabulary: detector words -> one canonical class and its layer (static, dynamic, or other).

The agent (which objects to project, track or only use to label points) and the server (which observations
become static objects or tracks) read this table alike, so a word the agent tracks is never dropped by the server.
Synonyms must not become separate objects ("traffic signal" and "traffic light" are one light), so every free-text
label goes through ``canonical_label``. Deterministic table look-up after normalisation (case, whitespace, '-'/'_', a
leading article, an English plural); ranking by text embeddings for unknown words is the query API's.
"""
from __future__ import annotations

import re
from typing import NamedTuple

STATIC = "static"
DYNAMIC = "dynamic"
OTHER = "other"  # labels points (the semantic map), makes no object

# canonical class -> (layer, synonyms as detectors write them; the canonical name is added)
CLASSES: dict[str, tuple[str, tuple[str, ...]]] = {
    "tree": (STATIC, ("tree trunk", "trunk", "palm tree", "street tree")),
    "traffic sign": (STATIC, ("sign", "road sign", "street sign", "stop sign", "yield sign", "give way sign",
                              "speed limit sign")),
    "traffic light": (STATIC, ("traffic signal", "signal light", "stop light", "stoplight", "traffic lamp",
                               "signal")),
    "pole": (STATIC, ("street light", "street lamp", "streetlight", "lamp post", "lamppost", "light pole",
                      "utility pole")),
    "car": (DYNAMIC, ("vehicle", "automobile", "van", "parked vehicle", "parked car", "truck", "suv", "taxi",
                      "pickup truck")),
    "cyclist": (DYNAMIC, ("bicyclist", "bike rider", "biker", "rider", "person riding a bicycle",
                          "person on a bike", "person riding a bike")),  # a bicycle alone is no cyclist
    "pedestrian": (DYNAMIC, ("person", "people", "walker", "man", "woman", "child", "persons")),
    "building": (OTHER, ("house",)),
}


class CanonicalLabel(NamedTuple):
    cls: str
    layer: str  # STATIC | DYNAMIC | OTHER


_TABLE: dict[str, CanonicalLabel] = {}
for _cls, (_layer, _synonyms) in CLASSES.items():
    for _word in (_cls, *_synonyms):
        if _word in _TABLE:
            raise RuntimeError(f"label table: {_word!r} is listed twice")
        _TABLE[_word] = CanonicalLabel(_cls, _layer)

_IRREGULAR_PLURALS = {"people": "person", "men": "man", "women": "woman", "children": "child"}


def normalise(text: str) -> str:
    """Lower case, '-'/'_'/runs of white space as one space, no leading article."""
    words = re.sub(r"[-_\s]+", " ", text.strip().lower())
    return re.sub(r"^(a|an|the) ", "", words)


def _singular(word: str) -> str:
    if word in _IRREGULAR_PLURALS:
        return _IRREGULAR_PLURALS[word]
    if word.endswith("ies") and len(word) > 4:
        return word[:-3] + "y"
    if word.endswith(("ches", "shes", "xes", "sses")):
        return word[:-2]
    if word.endswith("s") and not word.endswith("ss") and len(word) > 3:
        return word[:-1]
    return word


def canonical_label(text: str) -> CanonicalLabel | None:
    """(canonical class, layer) of a detector label, or None for a word the table does not know."""
    words = normalise(text)
    if not words:
        return None
    if words in _TABLE:
        return _TABLE[words]
    head, _, last = words.rpartition(" ")
    singular = f"{head} {_singular(last)}".strip()  # the plural is on the last word: "traffic lights"
    return _TABLE.get(singular)


def synonyms_of(cls: str) -> tuple[str, ...]:
    """Every word that maps to ``cls`` (canonical name first)."""
    layer_synonyms = CLASSES.get(cls)
    if layer_synonyms is None:
        raise KeyError(f"unknown canonical class {cls!r}; one of {sorted(CLASSES)}")
    return (cls, *layer_synonyms[1])
