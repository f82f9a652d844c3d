"""What a world is built from: a road graph, street polylines, footprints, trees and signals."""
from __future__ import annotations

from dataclasses import dataclass, field

import networkx as nx
import numpy as np

# carriageway width (m) by OSM highway class; also used by the procedural city
ROAD_WIDTHS = {
    "motorway": 14.0, "trunk": 12.0, "primary": 10.0, "secondary": 9.0, "tertiary": 8.0,
    "unclassified": 6.5, "residential": 6.5, "living_street": 5.5, "service": 4.0,
    "motorway_link": 6.0, "trunk_link": 6.0, "primary_link": 6.5, "secondary_link": 6.5, "tertiary_link": 6.0,
}
# service roads (car parks, driveways) are drivable but a person does not count their junctions
JUNCTION_CLASSES = frozenset(ROAD_WIDTHS) - {"service"}


@dataclass(frozen=True)
class Street:
    xy: np.ndarray  # (M,2) centreline, world metres
    width: float
    road_class: str


@dataclass(frozen=True)
class CityLayout:
    name: str
    graph: nx.Graph  # node attr "xy"; edge attrs "length", "width", "road_class"
    streets: tuple[Street, ...]
    footprints: tuple[np.ndarray, ...]  # building outlines (K,2), not closed
    heights: tuple[float, ...]
    trees: np.ndarray  # (T,2) tree positions given by the map
    signals: np.ndarray  # (S,2) traffic-signal positions on the road centreline
    drive_side: str = "right"
    projection: str = "none (procedural metric frame)"
    origin_latlon: tuple[float, float] | None = None
    extra: dict = field(default_factory=dict)


def junction_nodes(graph: nx.Graph) -> list:
    """Nodes where three or more street arms of counted classes meet."""
    out = []
    for n in graph.nodes:
        arms = sum(1 for _, _, d in graph.edges(n, data=True) if d["road_class"] in JUNCTION_CLASSES)
        if arms >= 3:
            out.append(n)
    return out
