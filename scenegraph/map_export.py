"""The semantic point-cloud map of the map layer as of a graph revision: PLY, PCD or LAS.

Each keyframe node gives T_world_keyframe as of the revision; its scan and per-point labels come from the
keyframe row. Every format holds x, y, z, a colour per SemanticKITTI class and the class id itself: PLY (binary,
written here: no dependency) and PCD (Open3D's tensor I/O) as the attribute ``label``; LAS 1.4 (laspy, point format
7) as the extra dimension ``semantic_kitti`` next to the nearest ASPRS classification.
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


MAP_FORMATS = ("ply", "pcd", "las")
# SemanticKITTI class -> ASPRS LAS classification (1 unclassified, 2 ground, 3 low vegetation, 5 high vegetation,
# 6 building, 11 road surface); the exact class stays in the extra dimension
ASPRS = {40: 11, 44: 2, 48: 2, 49: 2, 50: 6, 51: 6, 70: 5, 71: 5, 72: 3}


def map_format(out: str | Path) -> str:
    suffix = Path(out).suffix.lower().lstrip(".")
    if suffix not in MAP_FORMATS:
        from urbansg.core.errors import ValidationError

        raise ValidationError("--out", f"the file name says the format: .{', .'.join(MAP_FORMATS)}; got {Path(out).name!r}")
    return suffix


def export_semantic_map(store, out: str | Path, revision: int | None = None, voxel_m: float | None = 0.2) -> SemanticMap:
    nodes = store.nodes_as_of(revision, layer="map")
    poses = {(n.typed.agent_id, int(n.typed.seq)): pose_of_node(n.position, n.typed)
             for n in nodes}
    with store.read() as conn:
        rows = scene_inputs.keyframe_rows(conn, list(poses), with_scans=True)
    xyz, cls = semantic_cloud(((poses[k], rows[k][3], rows[k][2]) for k in sorted(rows)), voxel_m)
    path = {"ply": write_ply, "pcd": write_pcd, "las": write_las}[map_format(out)](out, xyz, cls)
    ids, counts = np.unique(cls, return_counts=True)
    return SemanticMap(path, len(rows), len(xyz), {int(i): int(c) for i, c in zip(ids, counts)})


def write_ply(out: str | Path, xyz: np.ndarray, classes: np.ndarray) -> Path:
    vertex = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                       ("blue", "u1"), ("label", "<i4")])
    vertex["x"], vertex["y"], vertex["z"] = xyz.T if len(xyz) else ([], [], [])
    colours = np.array([CLASS_COLOURS.get(int(c), (180, 180, 180)) for c in range(256)], dtype=np.uint8)
    rgb = colours[np.clip(classes, 0, 255).astype(int)]
    vertex["red"], vertex["green"], vertex["blue"] = rgb.T if len(rgb) else ([], [], [])
    vertex["label"] = classes
    header = ("ply\nformat binary_little_endian 1.0\ncomment urbansg semantic map (SemanticKITTI class ids)\n"
              f"element vertex {len(vertex)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty int label\nend_header\n")
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())
    return path


def _colours(classes: np.ndarray) -> np.ndarray:
    table = np.array([CLASS_COLOURS.get(int(c), (180, 180, 180)) for c in range(256)], dtype=np.uint8)
    return table[np.clip(classes, 0, 255).astype(int)].reshape(-1, 3)


def write_pcd(out: str | Path, xyz: np.ndarray, classes: np.ndarray) -> Path:
    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud()
    cloud.point.positions = o3d.core.Tensor(np.asarray(xyz, np.float32).reshape(-1, 3))
    cloud.point.colors = o3d.core.Tensor(_colours(classes))
    cloud.point.label = o3d.core.Tensor(np.asarray(classes, np.int32).reshape(-1, 1))
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.t.io.write_point_cloud(str(path), cloud):
        raise OSError(f"Open3D could not write {path}")
    return path


def write_las(out: str | Path, xyz: np.ndarray, classes: np.ndarray) -> Path:
    import laspy

    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    las = laspy.create(point_format=7, file_version="1.4")
    las.add_extra_dim(laspy.ExtraBytesParams(name="semantic_kitti", type=np.uint16,
                                             description="SemanticKITTI class id"))
    las.header.scales = np.array([0.001, 0.001, 0.001])
    las.header.offsets = xyz.min(axis=0) if len(xyz) else np.zeros(3)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    classes = np.asarray(classes, np.uint16)
    las.classification = np.array([ASPRS.get(int(c), 1) for c in classes], np.uint8)
    rgb = _colours(classes).astype(np.uint16) * 257  # LAS colours are 16-bit
    las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    las.semantic_kitti = classes
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    las.write(str(path))
    return path
