"""A detector derived from SemanticKITTI point labels: instance masks made by projecting labelled
points into the camera with its calibration. It exercises the real projection path on real data.

Things (cars, people, cyclists) carry instance ids in the labels; stuff classes (pole, traffic
sign, trunk) have none, so their points are split into objects by Euclidean clustering.
A mask is the object's projected points, each drawn as a small ellipse about as large as the gap
between neighbouring beams at its depth (a convex hull would swallow the hedge behind a pole); the
box is the points' extent.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from agent.detectors.base import DetectorError
from agent.vocabulary import kind_of
from urbansg.core import classes
from agent.projection import camera_coordinates
from urbansg.sources.base import CameraFrame, Detection2D, Frame

# SemanticKITTI class -> detector label
THING_LABELS = {classes.CAR: "car", classes.MOVING_CAR: "car", classes.PERSON: "person",
                classes.MOVING_PERSON: "person", classes.BICYCLIST: "cyclist", classes.MOVING_BICYCLIST: "cyclist"}
STUFF_LABELS = {classes.POLE: "pole", classes.TRAFFIC_SIGN: "traffic sign", classes.TRUNK: "tree"}
LABELLED_CLASSES = np.array(sorted(set(THING_LABELS) | set(STUFF_LABELS)), np.uint32)


def euclidean_clusters(xyz: np.ndarray, radius: float) -> np.ndarray:
    """Cluster id per point: connected components of the graph linking points closer than ``radius``."""
    if len(xyz) == 0:
        return np.zeros(0, np.int64)
    pairs = cKDTree(xyz).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(xyz), len(xyz)))
    return connected_components(graph, directed=False)[1]


def label_objects(labels: np.ndarray, xyz: np.ndarray, cluster_radius: float = 0.5) -> list[tuple[str, np.ndarray]]:
    """(label, point indices) per labelled object: things by instance id, stuff by clustering."""
    semantic, instance = labels & 0xFFFF, labels >> 16
    objects = []
    for cls, label in THING_LABELS.items():
        idx = np.flatnonzero(semantic == cls)
        for inst in np.unique(instance[idx]):
            if inst:
                objects.append((label, idx[instance[idx] == inst]))
    for cls, label in STUFF_LABELS.items():
        idx = np.flatnonzero(semantic == cls)
        cluster = euclidean_clusters(xyz[idx], cluster_radius)
        for c in np.unique(cluster):
            objects.append((label, idx[cluster == c]))
    return objects


class LabelDetector:
    name = "labels"

    def __init__(self, min_pixels_points: int = 8, cluster_radius: float = 0.5, max_range: float = 70.0,
                 beam_gap_rad: tuple[float, float] = (0.0012, 0.0035)) -> None:
        self.beam_gap_rad = beam_gap_rad  # half the angular gap (horizontal, vertical) between HDL-64E returns
        self.min_points = min_pixels_points
        self.cluster_radius = cluster_radius
        self.max_range = max_range

    def _splat(self, pix: np.ndarray, camera: CameraFrame) -> np.ndarray:
        """Points drawn as ellipses of one beam gap (an angle, so the same number of pixels at any depth).
        The dilation runs on the object's window only (a full image per object cost most of the detector)."""
        k = camera.intrinsics
        u, v = np.round(pix).astype(np.int64).T
        u, v = np.clip(u, 0, k.width - 1), np.clip(v, 0, k.height - 1)
        half_w = int(np.clip(np.ceil(self.beam_gap_rad[0] * k.fx), 1, 8))
        half_h = int(np.clip(np.ceil(self.beam_gap_rad[1] * k.fy), 1, 12))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * half_w + 1, 2 * half_h + 1))
        u0, v0 = max(int(u.min()) - half_w, 0), max(int(v.min()) - half_h, 0)
        u1, v1 = min(int(u.max()) + half_w + 1, k.width), min(int(v.max()) + half_h + 1, k.height)
        window = np.zeros((v1 - v0, u1 - u0), np.uint8)
        window[v - v0, u - u0] = 1
        mask = np.zeros((k.height, k.width), bool)
        # border value 0: nothing outside the window is set, as in a dilation of the whole image
        mask[v0:v1, u0:u1] = cv2.dilate(window, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        return mask

    def detect(self, frame: Frame, camera: CameraFrame, prompts: Sequence[str]) -> tuple[Detection2D, ...]:
        if frame.labels is None:
            raise DetectorError(f"frame {frame.index} has no SemanticKITTI labels (labels/NNNNNN.label)")
        k = camera.intrinsics
        labelled = np.flatnonzero(np.isin(frame.labels & 0xFFFF, LABELLED_CLASSES))  # project only object points
        p = camera_coordinates(frame.points[labelled], camera)
        depth = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = p[:, :2] / depth[:, None] * np.array([k.fx, k.fy], np.float32) + np.array([k.cx, k.cy], np.float32)
        in_view = (depth > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < k.width) & (uv[:, 1] >= 0) & (uv[:, 1] < k.height)
        in_view &= np.linalg.norm(frame.points[labelled, :3], axis=1) <= self.max_range
        view = labelled[in_view]
        uv, depth = uv[in_view], depth[in_view]
        wanted = {kind_of(p) for p in prompts}
        out = []
        for label, members in label_objects(frame.labels[view].astype(np.uint32), frame.points[view, :3],
                                            self.cluster_radius):
            if kind_of(label) not in wanted or len(members) < self.min_points:
                continue
            pix = uv[members]
            mask = self._splat(pix, camera)
            x0, y0 = pix.min(axis=0)
            x1, y1 = pix.max(axis=0) + 1.0
            out.append(Detection2D(label, 1.0, (float(x0), float(y0), float(min(x1, k.width)), float(min(y1, k.height))),
                                   mask, None))
        return tuple(out)
