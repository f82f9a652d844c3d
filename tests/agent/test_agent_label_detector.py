"""Label-derived detector + projection on real KITTI frames: the 3-D boxes of cars and poles found
through image masks agree with boxes computed directly from the labelled points.

The oracle groups labelled points itself (instance ids for cars; single-linkage clustering with
scipy.cluster.hierarchy for poles) and projects with P2 and Tr read straight from the files.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.cluster.hierarchy import fcluster, linkage

from urbansg.core.agent_config import PerceptionConfig
from agent.detectors.semantic_kitti import LabelDetector
from agent.preprocess import preprocess
from agent.projection import observe, project_cloud
from urbansg.sources.kitti import KittiSequence


def read_matrix(path, key):
    for line in path.read_text().splitlines():
        if line.startswith(key + ":"):
            M = np.eye(4)
            M[:3] = np.array(line.split()[1:], float).reshape(3, 4)
            return M
    raise KeyError(key)


def oracle_boxes(folder, index):
    """(label, aabb min, aabb max) of each car / pole in image_2, from the labelled points alone."""
    points = np.fromfile(folder / "velodyne" / f"{index:06d}.bin", np.float32).reshape(-1, 4)[:, :3].astype(float)
    labels = np.fromfile(folder / "labels" / f"{index:06d}.label", np.uint32)
    P2, Tr = read_matrix(folder / "calib.txt", "P2")[:3], read_matrix(folder / "Tr_velo_to_cam.txt", "Tr")
    cam = points @ Tr[:3, :3].T + Tr[:3, 3]
    uvw = np.column_stack([cam, np.ones(len(cam))]) @ P2.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    r = np.linalg.norm(points, axis=1)
    visible = (cam[:, 2] > 1.0) & (u >= 0) & (u < 1226) & (v >= 0) & (v < 370) & (r >= 2.0) & (r <= 70.0)
    semantic, instance = labels & 0xFFFF, labels >> 16
    out = []
    for cls in (10, 252):
        for inst in np.unique(instance[visible & (semantic == cls)]):
            member = visible & (semantic == cls) & (instance == inst)
            if member.sum() >= 30 and inst:
                out.append(("car", points[member].min(0), points[member].max(0)))
    pole = np.flatnonzero(visible & (semantic == 80))
    if len(pole) > 1:
        cluster = fcluster(linkage(points[pole], "single"), 0.5, "distance")
        for c in np.unique(cluster):
            member = pole[cluster == c]
            if len(member) >= 15:
                out.append(("pole", points[member].min(0), points[member].max(0)))
    return out


def aabb_iou(a_min, a_max, b_min, b_max) -> float:
    inter = np.prod(np.clip(np.minimum(a_max, b_max) - np.maximum(a_min, b_min), 0, None))
    return float(inter / (np.prod(a_max - a_min) + np.prod(b_max - b_min) - inter))


def test_label_detector_boxes_agree_with_labelled_points(shared_data):
    detector = LabelDetector()
    ious = {"car": [], "pole": []}
    for sequence in ("07", "09"):
        folder = shared_data / "kitti_mini" / sequence
        source = KittiSequence(folder)
        for index in (0, 4, 9):
            frame = source.frame(index)
            scan = preprocess(frame.points)
            camera = frame.cameras[0]
            projection = project_cloud(scan.cropped, camera)
            observations = [o for d in detector.detect(frame, camera, PerceptionConfig().prompts)
                            if (o := observe(d, projection, scan.cropped)) is not None]
            for label, lo, hi in oracle_boxes(folder, index):
                same = [o for o in observations if o.kind == label]
                best = max((aabb_iou(lo, hi, np.array(o.aabb_min), np.array(o.aabb_max)) for o in same), default=0.0)
                ious[label].append(best)
    for label, values in ious.items():
        values = np.array(values)
        print(f"{label}: n={len(values)} IoU min {values.min():.2f} p25 {np.percentile(values, 25):.2f} "
              f"median {np.median(values):.2f} >0.5: {np.mean(values > 0.5):.0%}")
        assert len(values) >= 5
        assert np.median(values) > 0.5
        assert np.mean(values > 0.5) >= 0.7


def test_frames_without_labels_are_refused(shared_data):
    from dataclasses import replace

    from agent.detectors.base import DetectorError

    frame = KittiSequence(shared_data / "kitti_mini" / "07").frame(0)
    with pytest.raises(DetectorError, match="no SemanticKITTI labels"):
        LabelDetector().detect(replace(frame, labels=None), frame.cameras[0], ["car"])
