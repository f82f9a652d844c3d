"""A seeded city of irregular blocks: jittered street grid, some streets removed, buildings per block."""
from __future__ import annotations

import networkx as nx
import numpy as np

from urbansg.sources.sim.layout import ROAD_WIDTHS, CityLayout, Street


def procedural_layout(seed: int = 0, blocks: tuple[int, int] = (5, 5), block_size: float = 90.0,
                      jitter: float = 12.0, drop_fraction: float = 0.12, park_fraction: float = 0.1) -> CityLayout:
    rng = np.random.default_rng(seed)
    nx_, ny_ = blocks[0] + 1, blocks[1] + 1
    gx, gy = np.meshgrid(np.arange(nx_) * block_size, np.arange(ny_) * block_size, indexing="ij")
    pts = np.stack([gx, gy], -1) + rng.uniform(-jitter, jitter, (nx_, ny_, 2))
    graph = nx.Graph()
    for i in range(nx_):
        for j in range(ny_):
            graph.add_node(i * ny_ + j, xy=pts[i, j])
    # the middle row and column are main roads; the rest are residential
    def road_class(i0, j0, i1, j1) -> str:
        return "primary" if (i0 == i1 == nx_ // 2) or (j0 == j1 == ny_ // 2) else "residential"

    candidates = []
    for i in range(nx_):
        for j in range(ny_):
            for di, dj in ((1, 0), (0, 1)):
                if i + di < nx_ and j + dj < ny_:
                    candidates.append((i, j, i + di, j + dj))
    for i0, j0, i1, j1 in candidates:
        a, b = i0 * ny_ + j0, i1 * ny_ + j1
        rc = road_class(i0, j0, i1, j1)
        graph.add_edge(a, b, length=float(np.linalg.norm(pts[i0, j0] - pts[i1, j1])), width=ROAD_WIDTHS[rc], road_class=rc)
    _drop_streets(graph, rng, drop_fraction)

    streets = tuple(
        Street(np.array([graph.nodes[a]["xy"], graph.nodes[b]["xy"]]), d["width"], d["road_class"])
        for a, b, d in graph.edges(data=True)
    )
    footprints, heights, trees = [], [], []
    for i in range(blocks[0]):
        for j in range(blocks[1]):
            quad = np.array([pts[i, j], pts[i + 1, j], pts[i + 1, j + 1], pts[i, j + 1]])
            inner = _shrink(quad, 12.0)
            if rng.random() < park_fraction:
                trees.extend(_park_trees(inner, rng))
                continue
            for fp in _split_block(inner, rng):
                footprints.append(fp)
                heights.append(float(rng.uniform(6.0, 24.0)))
    signals = _junction_signals(graph, rng)
    return CityLayout(
        name=f"procedural(seed={seed})",
        graph=graph,
        streets=streets,
        footprints=tuple(footprints),
        heights=tuple(heights),
        trees=np.array(trees).reshape(-1, 2),
        signals=signals,
        drive_side="right",
    )


def _drop_streets(graph: nx.Graph, rng: np.random.Generator, fraction: float) -> None:
    """Remove residential streets at random while the network stays connected (merges blocks)."""
    edges = [(a, b) for a, b, d in graph.edges(data=True) if d["road_class"] == "residential"]
    rng.shuffle(edges)
    target = int(fraction * graph.number_of_edges())
    for a, b in edges:
        if target <= 0:
            break
        data = graph.edges[a, b]
        graph.remove_edge(a, b)
        if nx.is_connected(graph) and graph.degree(a) >= 2 and graph.degree(b) >= 2:
            target -= 1
        else:
            graph.add_edge(a, b, **data)


def _shrink(quad: np.ndarray, margin: float) -> np.ndarray:
    """Pull a convex quad's corners toward its centroid by about ``margin`` metres."""
    c = quad.mean(0)
    d = quad - c
    r = np.linalg.norm(d, axis=1, keepdims=True)
    return c + d * np.maximum(r - margin * 1.41, 1.0) / r


def _split_block(quad: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """Cut a block into 2-4 buildings along its longer side, with alleys between them."""
    p0, p1, p2, p3 = quad
    long_first = np.linalg.norm(p1 - p0) >= np.linalg.norm(p3 - p0)
    if not long_first:
        p0, p1, p2, p3 = p1, p2, p3, p0
    n = int(rng.integers(2, 5))
    cuts = np.sort(rng.uniform(0.15, 0.85, n - 1))
    edges = np.concatenate([[0.0], cuts, [1.0]])
    out = []
    gap = 0.03
    for a, b in zip(edges[:-1], edges[1:]):
        a2, b2 = a + (gap if a > 0 else 0), b - (gap if b < 1 else 0)
        if b2 - a2 < 0.08:
            continue
        q = np.array([p0 + a2 * (p1 - p0), p0 + b2 * (p1 - p0), p3 + b2 * (p2 - p3), p3 + a2 * (p2 - p3)])
        out.append(q)
    return out


def _park_trees(quad: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    n = int(rng.integers(6, 14))
    u, v = rng.uniform(0.1, 0.9, n), rng.uniform(0.1, 0.9, n)
    p0, p1, p2, p3 = quad
    return [((1 - a) * (1 - b)) * p0 + (a * (1 - b)) * p1 + (a * b) * p2 + ((1 - a) * b) * p3 for a, b in zip(u, v)]


def _junction_signals(graph: nx.Graph, rng: np.random.Generator) -> np.ndarray:
    """Traffic signals on about half of the junctions where a main road is involved."""
    out = []
    for n in graph.nodes:
        classes = {d["road_class"] for _, _, d in graph.edges(n, data=True)}
        if graph.degree(n) >= 3 and "primary" in classes and rng.random() < 0.6:
            out.append(graph.nodes[n]["xy"])
    return np.array(out).reshape(-1, 2)
