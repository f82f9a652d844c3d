"""2-D multi-object tracking without learned weights, ByteTrack style, one tracker per camera.

Boxes move with a constant image velocity between frames, after compensating the camera's own
rotation: the caller passes the homography K R K^-1 of the camera's rotation since the last frame
(from the LiDAR odometry), and every track's box is warped by it first. Without it, a turn of the
vehicle (several degrees per frame at a junction) shifts every box by tens of pixels at once, the
velocity model points the wrong way, and tracks swap identities (measured on a simulated Oxford
drive: most identity switches happened in turns). Association is by IoU with the
Hungarian method; small, distant objects move more than their own width between frames, so a pair
without enough overlap may still match by centre distance (ranked below every IoU match). Two rounds: confident detections against every live track, then the weak
detections against the tracks still unmatched (this keeps occluded objects' identities instead of
starting new tracks). Unmatched confident detections start tracks; tracks unseen for more than
``max_misses`` frames are dropped. A track is reported once it has ``min_hits`` detections.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from urbansg.core.agent_config import TrackingConfig
from urbansg.sources.base import Detection2D


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of (N,4) and (M,4) x0 y0 x1 y1 boxes."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-9)


@dataclass
class Track:
    track_id: int
    box: np.ndarray  # x0 y0 x1 y1 at the last update (or prediction)
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(4))  # per frame
    hits: int = 1
    misses: int = 0

    def predicted(self) -> np.ndarray:
        return self.box + self.velocity * (self.misses + 1)

    def update(self, box: np.ndarray) -> None:
        step = (box - self.box) / (self.misses + 1)
        self.velocity = step if self.hits == 1 else 0.5 * self.velocity + 0.5 * step
        self.box = box
        self.hits += 1
        self.misses = 0


def warp_boxes(boxes: np.ndarray, H: np.ndarray) -> np.ndarray:
    """(N,4) x0 y0 x1 y1 boxes through a 3x3 homography: the bounding box of the warped corners (boxes
    whose corners would land behind the camera are returned unchanged)."""
    if len(boxes) == 0:
        return boxes
    x0, y0, x1, y1 = boxes.T
    corners = np.stack([np.stack([x0, y0], -1), np.stack([x1, y0], -1), np.stack([x0, y1], -1),
                        np.stack([x1, y1], -1)], axis=1)  # (N,4,2)
    h = corners @ H[:2, :2].T + H[:2, 2]
    w = corners @ H[2, :2] + H[2, 2]
    ok = np.all(w > 1e-6, axis=1)
    warped = h / np.where(w > 1e-6, w, 1.0)[..., None]
    out = np.concatenate([warped.min(axis=1), warped.max(axis=1)], axis=1)
    return np.where(ok[:, None], out, boxes)


def rotation_homography(K: np.ndarray, R_cur_prev: np.ndarray) -> np.ndarray:
    """Pixel map of a pure camera rotation: a direction d seen before is seen as R_cur_prev @ d now."""
    return K @ R_cur_prev @ np.linalg.inv(K)


@dataclass(frozen=True)
class TrackedDetection:
    detection: Detection2D
    track_id: int
    index: int = -1  # position of the detection in the list given to ``update``


class ByteTracker:
    def __init__(self, config: TrackingConfig = TrackingConfig(), first_id: int = 1) -> None:
        self.config = config
        self.tracks: list[Track] = []
        self._next_id = first_id

    def update(self, detections: tuple[Detection2D, ...] | list[Detection2D],
               H_cur_prev: np.ndarray | None = None) -> list[TrackedDetection]:
        """Associate one frame's detections; returns the reported (confirmed) ones with track ids.
        ``H_cur_prev``: homography of the camera's own motion since the previous frame (None: still)."""
        c = self.config
        if H_cur_prev is not None and self.tracks:
            warped = warp_boxes(np.array([t.box for t in self.tracks]), np.asarray(H_cur_prev, float))
            for track, box in zip(self.tracks, warped):
                track.box = box
        boxes = np.array([d.box_xyxy for d in detections], float).reshape(-1, 4)
        scores = np.array([d.score for d in detections], float)
        high = np.flatnonzero(scores >= c.high_score)
        low = np.flatnonzero((scores >= c.low_score) & (scores < c.high_score))
        assigned: dict[int, Track] = {}
        pending = list(range(len(self.tracks)))
        for candidates in (high, low):
            matches, pending = self._associate(pending, candidates, boxes)
            assigned.update(matches)
        for t in pending:
            self.tracks[t].misses += 1
        for det, track in assigned.items():
            track.update(boxes[det])
        for det in high:
            if det not in assigned:
                track = Track(self._next_id, boxes[det].copy())
                self._next_id += 1
                self.tracks.append(track)
                assigned[int(det)] = track
        self.tracks = [t for t in self.tracks if t.misses <= c.max_misses]
        return [TrackedDetection(detections[d], t.track_id, int(d)) for d, t in sorted(assigned.items())
                if t.hits >= c.min_hits]

    def _associate(self, pending: list[int], candidates: np.ndarray, boxes: np.ndarray):
        if not pending or len(candidates) == 0:
            return {}, pending
        predicted = np.array([self.tracks[t].predicted() for t in pending])
        similarity = self._similarity(predicted, boxes[candidates])
        rows, cols = linear_sum_assignment(-similarity)
        matches, used = {}, set()
        for r, col in zip(rows, cols):
            if similarity[r, col] > 0:
                matches[int(candidates[col])] = self.tracks[pending[r]]
                used.add(pending[r])
        return matches, [t for t in pending if t not in used]

    def _similarity(self, predicted: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """IoU where it reaches ``match_iou``; else a centre-distance score in (0, match_iou) inside the
        gate; 0 = no match."""
        iou = iou_matrix(predicted, boxes)
        centre_p = (predicted[:, :2] + predicted[:, 2:]) / 2
        centre_b = (boxes[:, :2] + boxes[:, 2:]) / 2
        distance = np.linalg.norm(centre_p[:, None] - centre_b[None], axis=2)
        diagonal = np.linalg.norm(predicted[:, 2:] - predicted[:, :2], axis=1)
        gate = np.maximum(diagonal, self.config.min_gate_px)[:, None]
        by_distance = np.where(distance < gate, self.config.match_iou * (1.0 - distance / gate) * 0.999, 0.0)
        return np.where(iou >= self.config.match_iou, iou, by_distance)
