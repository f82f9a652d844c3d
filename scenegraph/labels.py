"""The scene graph's view of the one vocabulary (urbansg.core.vocabulary): classes that become objects or tracks."""
from __future__ import annotations

from urbansg.core.vocabulary import CLASSES as _ALL
from urbansg.core.vocabulary import DYNAMIC, OTHER, STATIC, CanonicalLabel, normalise, synonyms_of
from urbansg.core.vocabulary import canonical_label as _canonical_label

CLASSES = {cls: entry for cls, entry in _ALL.items() if entry[0] != OTHER}  # the classes that make nodes

__all__ = ["CLASSES", "DYNAMIC", "STATIC", "CanonicalLabel", "canonical_label", "normalise", "synonyms_of"]


def canonical_label(text: str) -> CanonicalLabel | None:
    """(class, layer) of a label that makes an object or a track; None for other or unknown words."""
    label = _canonical_label(text)
    return None if label is None or label.layer == OTHER else label
