"""The scene graph as a Spark-DSG ``DynamicSceneGraph`` (the format of Hydra and its tools: the ``spark-dsg``
package's ``DynamicSceneGraph.load`` reads the file back).

Layers (urbansg -> DSG):
- static objects -> OBJECTS (layer 2), ``ObjectNodeAttributes``, symbol ``O``;
- dynamic tracks -> layer 2, partition 1 ("DYNAMIC_OBJECTS"), ``ObjectNodeAttributes``, symbol ``D``; their first and
  last sighting in the metadata and ``last_update_time_ns``;
- intersections and roads -> PLACES (layer 3), ``PlaceNodeAttributes``, symbols ``I`` and ``R`` (a road's polyline,
  ends and length in its metadata);
- keyframes -> AGENTS (layer 2, one partition per agent, named by a letter as Hydra names robots), ``AgentNodeAttributes``
  with the stamp and orientation, symbol ``K``.
Every node's symbol index is its urbansg node id; its metadata holds the node id, layer, kind, version, the revision
it became current and all urbansg attributes. Every urbansg edge between exported nodes becomes a DSG edge with its
kind (``on``, ``road_from``, ``road_to``, ``odometry``, ``loop``) and attributes in the metadata. The graph's
metadata names the revision. Class labels: a labelspace per object layer (the canonical classes present).
"""
from __future__ import annotations

import datetime
import string
from dataclasses import dataclass

import numpy as np

from urbansg.core.records import Box3, EdgeVersion, NodeVersion

DYNAMIC_PARTITION = 1
AGENT_LETTERS = string.ascii_lowercase + string.ascii_uppercase


@dataclass(frozen=True)
class DsgExport:
    revision: int
    nodes: dict[str, int]  # DSG layer name -> nodes written
    edges: int
    skipped_edges: int  # urbansg edges with an end outside the export (none in a consistent store)
    shared_pairs: int  # urbansg edges between a pair that already has one (a DSG holds one edge per pair)


def _rotation(quat_wxyz) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    w, x, y, z = quat_wxyz
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def _bounding_box(dsg, box: Box3):
    return dsg.BoundingBox(dsg.BoundingBoxType.OBB, np.asarray(box.size, np.float32),
                           np.asarray(box.center, np.float32), _rotation(box.quat_wxyz).astype(np.float32))


def _metadata(node: NodeVersion) -> dict:
    return {"urbansg_node_id": node.node_id, "layer": str(node.layer), "kind": node.kind, "version": node.version,
            "valid_from_revision": node.valid_from, "label": node.label, "attributes": node.attributes}


def _object(dsg, node: NodeVersion, class_ids: dict[str, int]):
    attrs = dsg.ObjectNodeAttributes()
    attrs.position = np.asarray(node.position, np.float64)
    attrs.name = node.label
    attrs.semantic_label = class_ids[node.label]
    if node.box is not None:
        attrs.bounding_box = _bounding_box(dsg, node.box)
    first, last = node.attributes.get("first_stamp"), node.attributes.get("last_stamp")
    if last is not None:
        attrs.last_update_time_ns = int(round(float(last) * 1e9))
    meta = _metadata(node)
    if first is not None:
        meta.update(first_seen=float(first), last_seen=float(last))
    attrs.metadata.set(meta)
    return attrs


def _place(dsg, node: NodeVersion):
    attrs = dsg.PlaceNodeAttributes()
    attrs.position = np.asarray(node.position, np.float64)
    attrs.name = node.kind
    attrs.metadata.set(_metadata(node))
    return attrs


def _keyframe(dsg, node: NodeVersion):
    attrs = dsg.AgentNodeAttributes()
    attrs.position = np.asarray(node.position, np.float64)
    attrs.timestamp = datetime.timedelta(seconds=float(node.attributes.get("stamp", 0.0)))
    x, y, z, w = node.attributes.get("quaternion_xyzw", (0.0, 0.0, 0.0, 1.0))
    attrs.world_R_body = dsg.Quaternion(w, x, y, z)
    attrs.metadata.set(_metadata(node))
    return attrs


def build_dsg(nodes: list[NodeVersion], edges: list[EdgeVersion], revision: int):
    """A ``spark_dsg.DynamicSceneGraph`` of the given node and edge versions (as of ``revision``)."""
    import spark_dsg as dsg

    graph = dsg.DynamicSceneGraph()
    layer_id = graph.layer_names  # {"OBJECTS": 2, "PLACES": 3, "AGENTS": 2, ...}
    objects, places, agents_layer = (layer_id[name].layer for name in ("OBJECTS", "PLACES", "AGENTS"))
    graph.add_layer(objects, dsg.PartitionId(DYNAMIC_PARTITION), "DYNAMIC_OBJECTS")
    static = sorted({n.label for n in nodes if n.layer == "static"})
    dynamic = sorted({n.label for n in nodes if n.layer == "dynamic"})
    static_ids, dynamic_ids = {c: i for i, c in enumerate(static)}, {c: i for i, c in enumerate(dynamic)}
    graph.set_labelspace(dsg.Labelspace(dict(enumerate(static))), objects, 0)
    graph.set_labelspace(dsg.Labelspace(dict(enumerate(dynamic))), objects, DYNAMIC_PARTITION)
    agents = sorted({n.attributes.get("agent_id", "") for n in nodes if n.layer == "map"})
    partition_of = {a: dsg.PartitionId(AGENT_LETTERS[i]) if i < len(AGENT_LETTERS) else dsg.PartitionId(1000 + i)
                    for i, a in enumerate(agents)}
    symbols, counts = {}, {"OBJECTS": 0, "DYNAMIC_OBJECTS": 0, "PLACES": 0, "AGENTS": 0}
    for node in nodes:
        if node.layer == "static":
            key, symbol, attrs, name = dsg.LayerKey(objects), "O", _object(dsg, node, static_ids), "OBJECTS"
        elif node.layer == "dynamic":
            key, symbol, name = dsg.LayerKey(objects, dsg.PartitionId(DYNAMIC_PARTITION)), "D", "DYNAMIC_OBJECTS"
            attrs = _object(dsg, node, dynamic_ids)
        elif node.layer == "road":
            key, symbol, attrs, name = dsg.LayerKey(places), "I" if node.kind == "intersection" else "R", \
                _place(dsg, node), "PLACES"
        elif node.layer == "map":
            key, symbol, attrs, name = dsg.LayerKey(agents_layer, partition_of[node.attributes.get("agent_id", "")]), \
                "K", _keyframe(dsg, node), "AGENTS"
        else:
            continue
        symbols[node.node_id] = dsg.NodeSymbol(symbol, node.node_id)
        graph.add_node(key, symbols[node.node_id], attrs)
        counts[name] += 1
    written = skipped = shared = 0
    for edge in edges:
        if edge.source not in symbols or edge.target not in symbols:
            skipped += 1
            continue
        attrs = dsg.EdgeAttributes()
        attrs.metadata.set({"kind": edge.kind, "urbansg_edge_id": edge.edge_id, "attributes": edge.attributes})
        if graph.insert_edge(symbols[edge.source], symbols[edge.target], attrs):
            written += 1
        else:
            shared += 1
    graph.metadata.set({"urbansg": {"revision": revision, "layers": "docs/EXPORTS.md"}})
    return graph, DsgExport(revision, counts, written, skipped, shared)
