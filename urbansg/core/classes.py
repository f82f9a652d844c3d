"""SemanticKITTI class ids: the one semantic table used everywhere (sim, loaders, detector)."""
from __future__ import annotations

import numpy as np

UNLABELED = 0
CAR = 10
BICYCLE = 11
PERSON = 30
BICYCLIST = 31
ROAD = 40
PARKING = 44
SIDEWALK = 48
BUILDING = 50
FENCE = 51
VEGETATION = 70
TRUNK = 71
POLE = 80
TRAFFIC_SIGN = 81
OTHER_OBJECT = 99  # SemanticKITTI has no traffic-light class; lights are "other-object"
TRAFFIC_LIGHT = OTHER_OBJECT
MOVING_CAR = 252
MOVING_BICYCLIST = 253
MOVING_PERSON = 254

CLASS_NAMES: dict[int, str] = {
    UNLABELED: "unlabeled",
    CAR: "car",
    BICYCLE: "bicycle",
    PERSON: "person",
    BICYCLIST: "bicyclist",
    ROAD: "road",
    PARKING: "parking",
    SIDEWALK: "sidewalk",
    BUILDING: "building",
    FENCE: "fence",
    VEGETATION: "vegetation",
    TRUNK: "trunk",
    POLE: "pole",
    TRAFFIC_SIGN: "traffic-sign",
    OTHER_OBJECT: "other-object",
    MOVING_CAR: "moving-car",
    MOVING_BICYCLIST: "moving-bicyclist",
    MOVING_PERSON: "moving-person",
}

# moving class -> its static counterpart (a parked car and a driving car are both "car" to a detector)
STATIC_OF_MOVING: dict[int, int] = {MOVING_CAR: CAR, MOVING_BICYCLIST: BICYCLIST, MOVING_PERSON: PERSON}
DYNAMIC_CLASSES = frozenset({MOVING_CAR, MOVING_BICYCLIST, MOVING_PERSON})


def pack_labels(semantic: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """SemanticKITTI label word: lower 16 bits class, upper 16 bits instance."""
    return (semantic.astype(np.uint32) & 0xFFFF) | (instance.astype(np.uint32) << 16)


def unpack_labels(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(semantic, instance) from SemanticKITTI label words."""
    labels = labels.astype(np.uint32)
    return labels & 0xFFFF, labels >> 16
