"""A simulated open-vocabulary 2-D detector and tracker on top of ground-truth instance masks.

Per visible instance: miss with probability
    p_miss = clip(miss_base + miss_per_m * distance + miss_occlusion * occluded_fraction, 0, 1);
a detected instance gets a synonym of its kind's label, or (probability ``confusion``) a label of a
confusable kind. Each image also gets Poisson(``false_positives_per_image``) spurious boxes.
Dynamic kinds carry tracker ids per camera; each frame a track switches to a fresh id with
probability ``id_switch``.

Two ways to drive it. Stateful (``detect(camera, views, shape)``): one random stream, frames fed in
order. Frame-addressable (``detect(..., frame=k)``, what the simulation uses): the draws of frame k come
from a generator seeded with (seed, k, camera), and a track's id is the last frame <= k at which its
(seed, camera, instance, frame)-seeded switch draw fired, so frame k is the same whether the frames
before it were generated or skipped (``--start-at``). A switch can then also fire on a frame where the
instance was not detected; the next sighting shows it.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import cv2
import numpy as np

from urbansg.sources.base import Detection2D

VOCABULARY: dict[str, tuple[str, ...]] = {
    "car": ("car", "vehicle", "automobile"),
    "parked_car": ("car", "vehicle", "parked car"),
    "pedestrian": ("person", "pedestrian"),
    "cyclist": ("cyclist", "bicyclist", "person riding a bicycle"),
    "tree": ("tree",),
    "pole": ("pole", "street lamp", "lamp post"),
    "traffic_sign": ("traffic sign", "road sign"),
    "traffic_light": ("traffic light", "traffic signal"),
    "building": ("building", "house"),
}
CONFUSABLE: dict[str, tuple[str, ...]] = {
    "car": ("cyclist",), "parked_car": ("building",), "pedestrian": ("cyclist", "pole"),
    "cyclist": ("pedestrian",), "tree": ("pole", "building"), "pole": ("traffic_sign", "traffic_light", "tree"),
    "traffic_sign": ("traffic_light", "pole"), "traffic_light": ("traffic_sign", "pole"), "building": ("tree",),
}
DYNAMIC_KINDS = frozenset({"car", "pedestrian", "cyclist"})


@dataclass(frozen=True)
class DetectorParams:
    miss_base: float = 0.05
    miss_per_m: float = 0.006  # +0.3 at 50 m
    miss_occlusion: float = 0.5  # times the occluded fraction of the object's silhouette
    min_pixels: int = 25  # smaller visible areas are never detected
    false_positives_per_image: float = 0.3
    confusion: float = 0.05
    id_switch: float = 0.02  # per track per frame
    score_mean: float = 0.75
    score_std: float = 0.1
    box_noise_px: float = 1.5


@dataclass(frozen=True)
class InstanceView:
    """An instance as one camera sees it: what the detector's error model depends on."""

    instance: int
    kind: str
    pixels: int
    distance: float
    occluded: float  # 0 = fully visible, 1 = hidden
    mask: np.ndarray  # (H,W) bool


def miss_probability(p: DetectorParams, distance: float, occluded: float) -> float:
    return float(np.clip(p.miss_base + p.miss_per_m * distance + p.miss_occlusion * occluded, 0.0, 1.0))


class SimDetector:
    """Stateful (for track ids): use one per agent and feed its frames in order."""

    def __init__(self, params: DetectorParams = DetectorParams(), seed: int | list[int] = 0) -> None:
        self.params = params
        self.rng = np.random.default_rng(seed)
        self._seed = [int(v) for v in np.atleast_1d(seed)]
        self._tracks: dict[tuple[str, int], int] = {}
        self._next_track = 1
        self._last_switch: dict[tuple[str, int], tuple[int, int]] = {}  # (camera, instance) -> (frame checked, last switch)

    def _track_id(self, camera_id: str, instance: int) -> int:
        key = (camera_id, instance)
        if key not in self._tracks or self.rng.random() < self.params.id_switch:
            self._tracks[key] = self._next_track
            self._next_track += 1
        return self._tracks[key]

    def _switches_at(self, camera_code: int, instance: int, frame: int) -> bool:
        rng = np.random.default_rng([*self._seed, 23, camera_code, instance, frame])
        return bool(rng.random() < self.params.id_switch)

    def _track_id_at(self, camera_id: str, instance: int, frame: int) -> int:
        """Frame-addressable id: built from the last switch frame <= ``frame`` (-1: none since frame 0).
        Walking on from a cached frame costs one draw per frame; a jump walks back to the last switch
        (about 1 / id_switch draws)."""
        code, key = _camera_code(camera_id), (camera_id, instance)
        checked, last = self._last_switch.get(key, (frame + 1, -1))
        if checked <= frame:
            for j in range(checked + 1, frame + 1):
                if self._switches_at(code, instance, j):
                    last = j
        else:
            last = next((j for j in range(frame, -1, -1) if self._switches_at(code, instance, j)), -1)
        self._last_switch[key] = (frame, last)
        return ((code << 20 | instance) << 22) | (last + 1)  # unique per (camera, instance, switch frame)

    def detect(self, camera_id: str, views: list[InstanceView], image_shape: tuple[int, int],
               frame: int | None = None) -> tuple[Detection2D, ...]:
        """``frame``: the frame number, for frame-addressable output (see the module doc); None = the
        stateful stream."""
        p = self.params
        rng = self.rng if frame is None else np.random.default_rng([*self._seed, 19, frame, _camera_code(camera_id)])
        out = []
        for v in views:
            if v.pixels < p.min_pixels or rng.random() < miss_probability(p, v.distance, v.occluded):
                continue
            kind = v.kind
            if rng.random() < p.confusion and CONFUSABLE.get(kind):
                kind = CONFUSABLE[kind][int(rng.integers(len(CONFUSABLE[kind])))]
            label = VOCABULARY[kind][int(rng.integers(len(VOCABULARY[kind])))]
            score = float(np.clip(rng.normal(p.score_mean - 0.3 * v.occluded - 0.002 * v.distance, p.score_std), 0.05, 0.99))
            track = None
            if v.kind in DYNAMIC_KINDS:
                track = (self._track_id(camera_id, v.instance) if frame is None
                         else self._track_id_at(camera_id, v.instance, frame))
            out.append(Detection2D(label, score, _noisy_box(v.mask, p.box_noise_px, rng, image_shape), v.mask, track))
        for _ in range(rng.poisson(p.false_positives_per_image)):
            out.append(_false_positive(image_shape, rng))
        return tuple(out)


def _camera_code(camera_id: str) -> int:
    """A stable 20-bit number per camera name (seeds and track ids; Python's hash() varies per process)."""
    return zlib.crc32(camera_id.encode()) & 0xFFFFF


def _noisy_box(mask: np.ndarray, noise: float, rng, shape) -> tuple[float, float, float, float]:
    ys, xs = np.nonzero(mask)
    box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float) + rng.normal(0, noise, 4)
    h, w = shape
    x0, x1 = np.clip(np.sort(box[[0, 2]]), 0, w)
    y0, y1 = np.clip(np.sort(box[[1, 3]]), 0, h)
    return (float(x0), float(y0), float(x1), float(y1))


def _false_positive(shape, rng) -> Detection2D:
    h, w = shape
    bw, bh = rng.uniform(0.03, 0.25) * w, rng.uniform(0.05, 0.35) * h
    x0, y0 = rng.uniform(0, w - bw), rng.uniform(0, h - bh)
    mask = np.zeros(shape, bool)
    mask[int(y0):int(np.ceil(y0 + bh)), int(x0):int(np.ceil(x0 + bw))] = True
    kinds = list(VOCABULARY)
    kind = kinds[int(rng.integers(len(kinds)))]
    label = VOCABULARY[kind][int(rng.integers(len(VOCABULARY[kind])))]
    return Detection2D(label, float(rng.uniform(0.3, 0.6)), (float(x0), float(y0), float(x0 + bw), float(y0 + bh)), mask, None)


def instance_views(instance_mask: np.ndarray, boxes: dict[int, tuple[str, np.ndarray]], T_camera_world: np.ndarray,
                   K: np.ndarray) -> list[InstanceView]:
    """Views of the instances in a mask; ``boxes`` maps instance -> (kind, (8,3) world box corners).

    The occluded fraction compares visible pixels with the area of the box's projected silhouette
    (convex hull of its corners, clipped to the image).
    """
    h, w = instance_mask.shape
    ids, counts = np.unique(instance_mask[instance_mask > 0], return_counts=True)
    image_rect = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32)
    views = []
    for inst, n in zip(ids.tolist(), counts.tolist()):
        if inst not in boxes:
            continue
        kind, corners = boxes[inst]
        pc = corners @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
        distance = float(np.linalg.norm(pc.mean(0)))
        occluded = 0.0
        if np.all(pc[:, 2] > 0.1):
            uv = (pc @ K.T)[:, :2] / pc[:, 2:3]
            hull = cv2.convexHull(uv.astype(np.float32))
            area, _ = cv2.intersectConvexConvex(hull, image_rect)
            if area > 0:
                occluded = float(np.clip(1.0 - n / area, 0.0, 1.0))
        views.append(InstanceView(inst, kind, n, distance, occluded, instance_mask == inst))
    return views
