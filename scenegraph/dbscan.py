"""DBSCAN on a k-d tree (scikit-learn is not a dependency).

Same definition as scikit-learn: a point is a core point when at least ``min_samples`` points (itself
included) lie within ``eps``; clusters are the core points connected through core neighbours, plus
the border points within ``eps`` of a core point. Unlike scikit-learn a border point within reach of
two clusters goes to the cluster of its nearest core point, so the clustering does not depend on input
order (cluster numbers follow the index of each cluster's first core point).
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


def dbscan(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """Cluster label per point, -1 for noise."""
    points = np.asarray(points, dtype=float)
    n = len(points)
    labels = np.full(n, -1, dtype=int)
    if n == 0:
        return labels
    tree = cKDTree(points)
    neighbours = tree.query_ball_point(points, eps)
    core = np.array([len(nb) >= min_samples for nb in neighbours])
    core_idx = np.flatnonzero(core)
    if len(core_idx) == 0:
        return labels
    rows = [i for i in core_idx for j in neighbours[i] if core[j]]
    cols = [j for i in core_idx for j in neighbours[i] if core[j]]
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    renumber: dict[int, int] = {}
    for i in core_idx:  # ascending index: cluster numbers follow the first core point
        renumber.setdefault(comp[i], len(renumber))
        labels[i] = renumber[comp[i]]
    core_tree = cKDTree(points[core_idx])
    for i in np.flatnonzero(~core):
        dist, k = core_tree.query(points[i])
        if dist <= eps:
            labels[i] = labels[core_idx[k]]
    return labels
