"""The semantic point-cloud map of the map layer as of a graph revision, written as a binary PLY.

Each keyframe node gives T_world_keyframe as of the revision; its scan and per-point labels come from the
keyframe row. The PLY holds x, y, z (float32), a colour per SemanticKITTI class and the class id itself.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graph_store import scene_inputs
from scenegraph.maplayer import pose_of_node, semantic_cloud

# a fixed colour per class (RGB), so maps from different runs compare by eye; others are grey
CLASS_COLOURS = {0: (120, 120, 120), 10: (245, 150, 100), 11: (245, 230, 100), 30: (255, 30, 30), 31: (255, 40, 200),
                 40: (255, 0, 255), 44: (255, 150, 255), 48: (75, 0, 75), 50: (0, 200, 255), 51: (50, 120, 255),
                 70: (0, 175, 0), 71: (0, 60, 135), 80: (150, 240, 255), 81: (0, 0, 255), 99: (255, 255, 50),
                 252: (245, 150, 100), 253: (255, 40, 200), 254: (255, 30, 30)}


@dataclass(frozen=True)
class SemanticMap:
    path: Path
    keyframes: int
    points: int
    classes: dict[int, int]  # class id -> points


def export_semantic_map(store, out: str | Path, revision: int | None = None, voxel_m: float | None = 0.2) -> SemanticMap:
    nodes = store.nodes_as_of(revision, layer="map")
    poses = {(n.typed.agent_id, int(n.typed.seq)): pose_of_node(n.position, n.typed)
             for n in nodes}
    with store.read() as conn:
        rows = scene_inputs.keyframe_rows(conn, list(poses), with_scans=True)
    xyz, cls = semantic_cloud(((poses[k], rows[k][3], rows[k][2]) for k in sorted(rows)), voxel_m)
    path = write_ply(out, xyz, cls)
    ids, counts = np.unique(cls, return_counts=True)
    return SemanticMap(path, len(rows), len(xyz), {int(i): int(c) for i, c in zip(ids, counts)})


def write_ply(out: str | Path, xyz: np.ndarray, classes: np.ndarray) -> Path:
    vertex = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                       ("blue", "u1"), ("label", "<u2")])
    vertex["x"], vertex["y"], vertex["z"] = xyz.T if len(xyz) else ([], [], [])
    colours = np.array([CLASS_COLOURS.get(int(c), (180, 180, 180)) for c in range(256)], dtype=np.uint8)
    rgb = colours[np.clip(classes, 0, 255).astype(int)]
    vertex["red"], vertex["green"], vertex["blue"] = rgb.T if len(rgb) else ([], [], [])
    vertex["label"] = classes
    header = ("ply\nformat binary_little_endian 1.0\ncomment urbansg semantic map (SemanticKITTI class ids)\n"
              f"element vertex {len(vertex)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty ushort label\nend_header\n")
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())
    return path
