"""A Spark-DSG ``DynamicSceneGraph`` file read as a prior map: the nodes and edges a store imports (``urbansg import
dsg``), in urbansg's layers (the inverse of ``scenegraph.dsg_export``).

OBJECTS (layer 2, partition 0) become static objects, its partition 1 (urbansg's DYNAMIC_OBJECTS) dynamic tracks,
PLACES (layer 3) road-layer nodes (kind ``intersection`` or ``road`` when the node says so, else ``place``). A node
exported by urbansg keeps its label, kind and attributes from its metadata; another DSG's node takes its label from
its name or its layer's labelspace. Keyframes (AGENTS) are not imported: without their scans they cannot take part
in SLAM. Other layers (rooms, buildings) are counted and left out. Every imported node is marked ``imported`` in its
attributes: the scene-graph builder leaves such nodes alone.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from urbansg.core.records import Box3


@dataclass(frozen=True)
class PriorNode:
    dsg_id: str
    layer: str
    kind: str
    label: str
    position: tuple[float, float, float]
    box: Box3 | None
    attributes: dict


@dataclass(frozen=True)
class PriorMap:
    nodes: tuple[PriorNode, ...]
    edges: tuple[tuple[str, str, str], ...]  # (source dsg id, target dsg id, kind)
    skipped: dict = field(default_factory=dict)  # DSG layer -> nodes left out


def _box(bbox) -> Box3 | None:
    from scipy.spatial.transform import Rotation

    if bbox is None or not bbox.is_valid():
        return None
    x, y, z, w = Rotation.from_matrix(np.asarray(bbox.world_R_center, np.float64)).as_quat()
    return Box3(tuple(float(v) for v in bbox.world_P_center), tuple(float(v) for v in bbox.dimensions), (w, x, y, z))


def read_dsg(path: str) -> PriorMap:
    import spark_dsg as dsg

    graph = dsg.DynamicSceneGraph.load(str(path))
    layer_id = graph.layer_names
    objects, places = layer_id["OBJECTS"].layer, layer_id["PLACES"].layer
    nodes, kept, skipped = [], set(), {}
    for node in graph.nodes:
        key = node.layer
        meta = node.attributes.metadata.get() or {}
        if key.layer == objects and key.partition == 0:
            layer = "static"
        elif key.layer == objects and key.partition == 1:
            layer = "dynamic"
        elif key.layer == places and key.partition == 0:
            layer = "road"
        else:
            skipped[str(key)] = skipped.get(str(key), 0) + 1
            continue
        attrs = node.attributes
        name = getattr(attrs, "name", "") or ""
        label = meta.get("label") or name or _labelspace_name(graph, key, getattr(attrs, "semantic_label", None))
        kind = meta.get("kind") or (name if layer == "road" and name in ("intersection", "road") else
                                    "place" if layer == "road" else label or "object")
        attributes = {**(meta.get("attributes") or {}), "imported": True, "dsg_id": str(node.id)}
        box = _box(getattr(attrs, "bounding_box", None)) if layer != "road" else None
        nodes.append(PriorNode(str(node.id), layer, kind, label or kind, tuple(float(v) for v in attrs.position), box,
                               attributes))
        kept.add(str(node.id))
    edges = tuple((str(dsg.NodeSymbol(e.source)), str(dsg.NodeSymbol(e.target)),
                   (e.info.metadata.get() or {}).get("kind", "dsg")) for e in graph.edges)
    return PriorMap(tuple(nodes), tuple(e for e in edges if e[0] in kept and e[1] in kept), skipped)


def _labelspace_name(graph, key, semantic_label) -> str:
    if semantic_label is None:
        return ""
    try:
        return graph.get_labelspace(key.layer, key.partition).get_category(semantic_label) or ""
    except Exception:  # noqa: BLE001 - a DSG without a labelspace for the layer: no name
        return ""
