"""Linking many tracks at once gives each the link ``link_track`` gives it alone (the oracle: every road and
intersection measured), and the pruned polyline distance is ``point_polyline_distance`` to the last bit."""
from __future__ import annotations

import numpy as np
import pytest

from scenegraph.roads import build_road_graph
from scenegraph.track_links import PolylineDistance, link_many
from scenegraph.tracks import Track, link_track, point_polyline_distance
from urbansg.core.scenegraph_config import TrackParams


def _street(corners, spacing=2.0) -> np.ndarray:
    pts = [np.array(corners[0], float)]
    for a, b in zip(corners[:-1], corners[1:]):
        n = max(1, int(np.hypot(b[0] - a[0], b[1] - a[1]) / spacing))
        pts += [np.array(a, float) + (np.array(b, float) - a) * t for t in np.linspace(0, 1, n + 1)[1:]]
    xy = np.array(pts)
    return np.column_stack([xy, np.zeros(len(xy))])


@pytest.fixture(scope="module")
def city():
    """Three drives over a grid of 100 m blocks: through roads, dead ends and a few intersections."""
    return build_road_graph({"a": _street([(0, 0), (300, 0), (300, 200), (100, 200)]),
                             "b": _street([(0, 100), (300, 100), (300, 300)]),
                             "c": _street([(200, -50), (200, 300), (0, 300)])})


def _tracks(rng, n: int) -> list[Track]:
    out = []
    for k in range(n):
        length = int(rng.integers(1, 60))
        start = rng.uniform(-80, 380, 2)
        step = rng.normal(0, 2.0 if k % 2 else 0.2, (length, 2))  # moving and parked
        xy = start + np.cumsum(step, axis=0)
        out.append(Track(("a", k, "cam"), 0, "car", np.arange(length, dtype=float),
                         np.column_stack([xy, rng.normal(0, 0.1, length)]), 0.0, "parked"))
    return out


def test_many_tracks_get_the_links_each_gets_alone(city):
    assert city.intersections and len(city.roads) >= 5
    tracks = _tracks(np.random.default_rng(7), 600)
    alone = [link_track(t, city) for t in tracks]
    assert link_many(tracks, city) == alone
    kinds = {None if link is None else link.kind for link in alone}
    assert kinds == {None, "road", "intersection"}  # the cases of the rule all occur


@pytest.mark.parametrize("params", [TrackParams(intersection_link_radius_m=0.0),
                                    TrackParams(link_max_distance_m=5.0, intersection_link_radius_m=40.0),
                                    TrackParams(link_samples=3)])
def test_the_same_links_under_other_radii_and_sample_counts(city, params):
    tracks = _tracks(np.random.default_rng(11), 300)
    assert link_many(tracks, city, params) == [link_track(t, city, params) for t in tracks]


def test_no_tracks_or_no_roads(city):
    empty = build_road_graph({})
    tracks = _tracks(np.random.default_rng(3), 5)
    assert link_many([], city) == []
    assert link_many(tracks, empty) == [link_track(t, empty) for t in tracks] == [None] * 5


@pytest.mark.parametrize("line", [
    np.array([[3.0, 4.0, 0.0]]),  # a single point
    np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]),
    np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [5.0, 5.0, 0.0], [5.0, 5.0, 0.0], [40.0, -3.0, 1.0]]),  # repeats
    None,  # a long random walk
])
def test_pruned_polyline_distance_is_the_same_to_the_last_bit(line):
    rng = np.random.default_rng(5)
    if line is None:
        line = np.column_stack([np.cumsum(rng.normal(0, 3, (400, 2)), axis=0), np.zeros(400)])
    points = rng.uniform(-120, 120, (4000, 3))
    assert np.array_equal(PolylineDistance(line)(points), point_polyline_distance(points, line))
