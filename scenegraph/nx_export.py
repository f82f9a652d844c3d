"""The scene graph as a networkx graph, for networkx users: node-link JSON or GraphML.

One ``networkx.MultiDiGraph`` node per urbansg node (key: the node id) with layer, kind, label, version,
valid_from, x, y, z and, when it has one, the box (box_cx ... box_qz); one edge per urbansg edge (key: its edge id)
with its kind. The other attributes are kept as one JSON text (``attributes``), since GraphML holds only scalars.
"""
from __future__ import annotations

import json

from urbansg.core.records import EdgeVersion, NodeVersion

BOX_FIELDS = ("cx", "cy", "cz", "sx", "sy", "sz", "qw", "qx", "qy", "qz")


def build_networkx(nodes: list[NodeVersion], edges: list[EdgeVersion], revision: int):
    import networkx as nx

    graph = nx.MultiDiGraph(revision=revision)
    for n in nodes:
        data = {"layer": str(n.layer), "kind": n.kind, "label": n.label, "version": n.version,
                "valid_from": n.valid_from, "x": n.position[0], "y": n.position[1], "z": n.position[2],
                "attributes": json.dumps(n.attributes, sort_keys=True)}
        if n.box is not None:
            data.update({f"box_{f}": float(v) for f, v in zip(BOX_FIELDS, (*n.box.center, *n.box.size,
                                                                            *n.box.quat_wxyz))})
        graph.add_node(n.node_id, **data)
    for e in edges:
        if e.source in graph and e.target in graph:
            graph.add_edge(e.source, e.target, key=e.edge_id, kind=e.kind, valid_from=e.valid_from,
                           attributes=json.dumps(e.attributes, sort_keys=True))
    return graph


def write_networkx(graph, path: str, fmt: str) -> None:
    import networkx as nx

    if fmt == "graphml":
        nx.write_graphml(graph, path)
    else:
        with open(path, "w") as f:
            json.dump(nx.node_link_data(graph, edges="edges"), f)
