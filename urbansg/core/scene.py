"""The scene graph's value types: its layers, and the typed attributes of each kind of node (as Spark-DSG has typed
node attributes). The builder writes them, the store keeps them as JSON, evaluation, pictures and the query API read
them back through ``attributes_of`` (a stored version that lacks a newer field gets its default)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import StrEnum


class Layer(StrEnum):
    """A node's layer (root -> roads and intersections -> static objects -> dynamic objects -> map)."""

    ROAD = "road"  # intersections and roads
    STATIC = "static"  # fused static objects
    DYNAMIC = "dynamic"  # tracks, parked or moving
    MAP = "map"  # keyframes at their optimised poses


@dataclass(frozen=True)
class StaticObjectAttributes:
    n_observations: int = 0
    n_keyframes: int = 0
    confirmed: bool = True  # enough evidence to be believed (versions older than the evidence rule: believed)
    existence: float = 1.0  # noisy-or of each keyframe's best score
    class_votes: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class IntersectionAttributes:
    intersection_id: int = -1
    n_turn_points: int = 0
    agents: tuple[str, ...] = ()  # the agents that drove through it


@dataclass(frozen=True)
class RoadAttributes:
    road_id: int = -1
    kind: str = ""  # "through" | "dead_end" | "free"
    ends: tuple[int | None, ...] = ()  # intersection ids (None: a dead end)
    length_m: float = 0.0
    traversals: int = 0
    agents: tuple[str, ...] = ()
    polyline: tuple[tuple[float, float], ...] = ()  # world x, y


@dataclass(frozen=True)
class TrackAttributes:
    parked: bool = False
    agent_id: str = ""
    camera: str = ""
    instance: int = -1  # the agent's 2-D track id
    segment: int = 0  # pieces of one 2-D track split at jumps
    motion_m: float = 0.0  # trimmed motion extent
    n_observations: int = 0
    first_stamp: float | None = None
    last_stamp: float | None = None


@dataclass(frozen=True)
class KeyframeAttributes:
    agent_id: str = ""
    seq: int = -1
    stamp: float | None = None
    n_points: int = 0
    quaternion_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    semantic_points: dict[str, int] = field(default_factory=dict)  # class -> points of that class in the scan


NodeAttributes = (StaticObjectAttributes | IntersectionAttributes | RoadAttributes | TrackAttributes
                  | KeyframeAttributes)


def layer_of(text: str) -> Layer | str:
    """A stored or received layer name as the enum (a name this version does not know stays text)."""
    return Layer(text) if text in Layer.__members__.values() else text


def attributes_type(layer: str, kind: str) -> type | None:
    """The attribute type of a (layer, kind) node, or None for a kind without one."""
    if layer == Layer.STATIC:
        return StaticObjectAttributes
    if layer == Layer.DYNAMIC:
        return TrackAttributes
    if layer == Layer.ROAD:
        return {"intersection": IntersectionAttributes, "road": RoadAttributes}.get(kind)
    if layer == Layer.MAP and kind == "keyframe":
        return KeyframeAttributes
    return None


def _frozen(value):
    if isinstance(value, list):
        return tuple(_frozen(v) for v in value)
    return value


def attributes_of(layer: str, kind: str, stored: dict) -> NodeAttributes | None:
    """Typed attributes from a stored JSON dict (fields it lacks keep their defaults; unknown keys are ignored)."""
    cls = attributes_type(layer, kind)
    if cls is None:
        return None
    known = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: _frozen(v) for k, v in (stored or {}).items() if k in known})


def _json(value):
    if isinstance(value, (tuple, list)):
        return [_json(v) for v in value]
    if isinstance(value, dict):
        return {k: _json(v) for k, v in value.items()}
    return value


def attributes_dict(attributes: NodeAttributes) -> dict:
    """What the store keeps: a JSON-ready dict (tuples as lists, as they come back from JSON)."""
    return {f.name: _json(getattr(attributes, f.name)) for f in dataclasses.fields(attributes)}
