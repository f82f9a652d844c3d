"""Ground truth of a simulated run in the form the report needs (no gRPC, no SQL).

Everything here is in the simulator's world frame; ``urbansg.evaluation.report`` aligns it to the estimate.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from scenegraph.boxes import GroundBox

# simulator object kinds -> the scene graph's canonical static classes (the paper's three)
SIM_KIND_TO_CLASS = {"tree": "tree", "traffic_sign": "traffic sign", "traffic_light": "traffic light"}


@dataclass(frozen=True)
class GtObject:
    id: int  # the simulator's instance id (the same id the LiDAR labels and camera masks carry)
    cls: str  # canonical class
    box: GroundBox  # world frame


@dataclass(frozen=True)
class GtActor:
    """A road user of the simulator: a moving actor (sim.traffic.Actor) or a parked car (a static world object)."""
    id: int  # the simulator's instance id
    kind: str  # car | cyclist | pedestrian | parked_car
    parked: bool  # stands still: ``where`` is the same at every time
    where: Callable  # (N,) simulator times -> (N, 2) world ground-plane positions

    def xy(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.broadcast_to(np.asarray(self.where(t), dtype=float).reshape(-1, 2), (len(t), 2))


@dataclass(frozen=True)
class _OnPath:
    actor: object  # sim.traffic.Actor

    def __call__(self, t):
        return self.actor.state(t)[0]  # the simulator's own position at time t (the one it renders)


@dataclass(frozen=True)
class _Standing:
    xy: tuple

    def __call__(self, t):
        return np.broadcast_to(np.asarray(self.xy, dtype=float), (len(np.atleast_1d(t)), 2))


def road_users(world) -> tuple[GtActor, ...]:
    """The world's moving actors and parked cars."""
    moving = tuple(GtActor(int(a.id), a.kind, False, _OnPath(a)) for a in world.actors)
    parked = tuple(GtActor(int(o.id), o.kind, True, _Standing((float(o.center[0]), float(o.center[1]))))
                   for o in world.objects if o.kind == "parked_car")
    return moving + parked


@dataclass(frozen=True)
class GroundTruth:
    T_world_keyframe: dict  # (agent_id, seq) -> 4x4 world pose of the keyframe's LiDAR frame
    objects: tuple[GtObject, ...]  # static objects of the evaluated classes (the whole world)
    seen_any: frozenset  # object ids observed by at least one agent
    seen_all: frozenset  # object ids observed by every agent
    junctions: np.ndarray  # (J, 2) every junction cluster of the world
    trajectories_xy: dict  # agent_id -> (N, 2) ground-truth positions along the whole drive (dense)
    actors: tuple = ()  # GtActor: the moving actors and parked cars (dynamic tracks are scored against them)
    keyframe_stamps: dict = field(default_factory=dict)  # (agent_id, seq) -> simulator (source) stamp


def _gt_objects(world, class_of: dict) -> tuple[GtObject, ...]:
    return tuple(GtObject(int(o.id), class_of[o.kind], GroundBox(tuple(map(float, o.center)), tuple(map(float, o.size)),
                                                                 float(o.yaw)))
                 for o in world.objects if o.kind in class_of)


def static_objects(world) -> tuple[GtObject, ...]:
    return _gt_objects(world, SIM_KIND_TO_CLASS)


JUDGED_KINDS = ("tree", "traffic_sign", "traffic_light", "pole")  # street furniture a merge/split is judged on


def furniture(world) -> tuple[GtObject, ...]:
    """Every static object a fused node can be made of (the evaluated classes and poles, which are fused and
    voted but not scored), for judging merges and splits: a merge of two views of one pole is right."""
    return _gt_objects(world, {k: k for k in JUDGED_KINDS})


def visible_objects(caster, objects, sensor_xyz: np.ndarray, max_range_m: float = 30.0) -> set[int]:
    """Objects in range of a sensor position whose centre (or top) a ray reaches unobstructed.

    A proxy for 'the agent saw it' when the agent's own detector output is not at hand (the demo's
    agents run in other processes): a ray from the sensor to the box centre and one to 80 % of its
    height; visible when either first hits the object itself."""
    seen: set[int] = set()
    for origin in np.atleast_2d(sensor_xyz):
        near = [o for o in objects if np.hypot(*(np.asarray(o.box.center[:2]) - origin[:2])) <= max_range_m]
        if not near:
            continue
        targets = np.array([t for o in near for t in (o.box.center, (*o.box.center[:2], 0.8 * o.box.size[2]))])
        ids = np.repeat([o.id for o in near], 2)
        d = targets - origin
        hits = caster.static.cast(np.hstack([np.broadcast_to(origin, d.shape), d / np.linalg.norm(d, axis=1)[:, None]])
                                  .astype(np.float32), caster.nthreads)
        instance = np.where(np.isfinite(hits[0]), caster.static.mesh.instance[np.where(np.isfinite(hits[0]), hits[1], 0)], 0)
        seen |= {int(i) for i, inst in zip(ids, instance) if inst == i}
    return seen


def turned_junctions(junctions: np.ndarray, trajectories_xy: dict, radius_m: float = 25.0,
                     min_turn_deg: float = 45.0, pass_m: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """(indices of junctions some agent passed within ``pass_m``, indices where one turned by more than
    ``min_turn_deg`` between entering and leaving the ``radius_m`` disc around it, on any of its visits: a drive
    that starts at a junction straight ahead and later comes back to turn there has turned there)."""
    passed, turned = set(), set()
    for xy in trajectories_xy.values():
        xy = np.asarray(xy, float)
        if len(xy) < 2:
            continue
        for j, c in enumerate(np.asarray(junctions, float).reshape(-1, 2)):
            d = np.linalg.norm(xy - c, axis=1)
            if d.min() > pass_m:
                continue
            passed.add(j)
            if j in turned:
                continue
            for a, b in _visits(d, radius_m, pass_m):
                if a < 1 or b + 1 >= len(xy):
                    continue  # the drive starts or ends inside: no entry or exit heading
                h_in = np.arctan2(*(xy[a] - xy[a - 1])[::-1])
                h_out = np.arctan2(*(xy[b + 1] - xy[b])[::-1])
                if np.degrees(abs((h_out - h_in + np.pi) % (2 * np.pi) - np.pi)) > min_turn_deg:
                    turned.add(j)
                    break
    return np.array(sorted(passed), int), np.array(sorted(turned), int)


def _visits(d: np.ndarray, radius_m: float, pass_m: float) -> list[tuple[int, int]]:
    """(first, last) sample of each contiguous run inside the ``radius_m`` disc that comes within ``pass_m``."""
    inside = np.flatnonzero(d <= radius_m)
    runs = np.split(inside, np.flatnonzero(np.diff(inside) > 1) + 1) if len(inside) else []
    return [(int(r[0]), int(r[-1])) for r in runs if d[r].min() <= pass_m]


def build_ground_truth(sim, keyframe_stamps: dict, agent_index: dict, seen_by_agent: dict | None = None,
                       frames: dict | None = None, visible_range_m: float = 30.0) -> GroundTruth:
    """Ground truth of the keyframes a run stored.

    ``keyframe_stamps``: (agent_id, seq) -> SOURCE stamp (store stamp minus the agents' time offset);
    ``agent_index``: agent_id -> the simulation's agent index; ``frames``: agent_id -> number of frames driven
    (for the dense trajectory; default: the simulation's frame count); ``seen_by_agent``: agent_id -> GT object
    ids the agent observed (default: line-of-sight from its keyframes within ``visible_range_m``)."""
    T = {k: sim.gt_T_world_lidar(agent_index[k[0]], float(t)) for k, t in keyframe_stamps.items()}
    objects = static_objects(sim.world)
    if seen_by_agent is None:
        seen_by_agent = {a: visible_objects(sim.caster, objects, np.array([T[k][:3, 3] for k in T if k[0] == a]),
                                            visible_range_m) for a in agent_index}
    sets = [set(seen_by_agent.get(a, ())) for a in agent_index]
    traj = {}
    for a, i in agent_index.items():
        stamps = sim.stamps(i)[: (frames or {}).get(a, len(sim.stamps(i)))]
        traj[a] = np.array([sim.gt_T_world_lidar(i, float(t))[:2, 3] for t in stamps])
    junctions = np.array([j.xy for j in sim.world.junctions], float).reshape(-1, 2)
    return GroundTruth(T, objects, frozenset(set().union(*sets)) if sets else frozenset(),
                       frozenset(set.intersection(*sets)) if sets else frozenset(), junctions, traj,
                       road_users(sim.world), {k: float(t) for k, t in keyframe_stamps.items()})
