"""The agent's use of the one vocabulary (urbansg.core.vocabulary): which detections become static observations, which
go through the 2-D tracker, which only label points, and the SemanticKITTI class of a label's points (for the
semantic map layer). The words and their classes are the server's, so nothing the agent tracks is dropped there."""
from __future__ import annotations

from enum import Enum
from functools import lru_cache

from urbansg.core import classes
from urbansg.core.vocabulary import DYNAMIC, STATIC, canonical_label, normalise

__all__ = ["Role", "SEMANTIC_CLASS", "kind_of", "normalise", "role_of", "semantic_class_of"]


class Role(str, Enum):
    STATIC = STATIC
    DYNAMIC = DYNAMIC
    OTHER = "other"


# canonical class -> SemanticKITTI class of its points
SEMANTIC_CLASS = {"tree": classes.TRUNK, "pole": classes.POLE, "traffic sign": classes.TRAFFIC_SIGN,
                  "traffic light": classes.TRAFFIC_LIGHT, "car": classes.CAR, "cyclist": classes.BICYCLIST,
                  "pedestrian": classes.PERSON, "building": classes.BUILDING}


@lru_cache(maxsize=4096)  # called per detection and point set; labels are few
def kind_of(label: str) -> str | None:
    found = canonical_label(label)
    return found.cls if found else None


def role_of(label: str) -> Role:
    found = canonical_label(label)
    return Role(found.layer) if found else Role.OTHER


def semantic_class_of(label: str) -> int:
    """SemanticKITTI class id for the label's points (0 = unlabeled)."""
    kind = kind_of(label)
    return SEMANTIC_CLASS.get(kind, classes.UNLABELED) if kind else classes.UNLABELED
