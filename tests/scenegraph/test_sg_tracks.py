"""Dynamic tracks: jumps split, parked vs moving, order independence, linking to roads."""
from __future__ import annotations

import numpy as np

from scenegraph.roads import build_road_graph
from scenegraph.track_links import link_many
from scenegraph.tracks import MOVING, PARKED, DynamicObservation, build_tracks, motion_extent


def link_tracks(tracks, roads):
    """The links of the tracks that have one (the builder's bulk linking)."""
    return [link for link in link_many(list(tracks.tracks), roads) if link is not None]


def observations(xy, agent="a", camera="front", instance=5, label="car", t0=0.0):
    return [DynamicObservation(agent, camera, instance, t0 + 0.1 * k, (float(x), float(y), 0.0), label, (agent, camera, instance, k))
            for k, (x, y) in enumerate(xy)]


def line(start, end, n):
    return np.linspace(start, end, n)


def test_a_40_m_jump_splits_the_track_in_two():
    xy = np.vstack([line((0, 0), (10, 0), 20), line((50, 0), (60, 0), 20)])  # 40 m between the halves
    tracks = build_tracks(observations(xy)).tracks
    assert [t.segment for t in tracks] == [0, 1]
    assert [len(t.stamps) for t in tracks] == [20, 20]
    assert tracks[1].positions[0][0] == 50.0
    assert len(build_tracks(observations(np.vstack([line((0, 0), (10, 0), 20), line((35, 0), (45, 0), 20)]))).tracks) == 1


def test_a_car_that_moves_5_m_is_parked_and_20_m_moving():
    (parked,) = build_tracks(observations(line((0, 0), (5, 0), 30))).tracks
    (moving,) = build_tracks(observations(line((0, 0), (20, 0), 30))).tracks
    assert (parked.state, moving.state) == (PARKED, MOVING)
    assert np.isclose(parked.motion_m, trimmed_oracle(line((0, 0), (0, 5), 30)))
    assert np.isclose(moving.motion_m, trimmed_oracle(line((0, 0), (20, 0), 30))) and moving.motion_m > 15.0


def trimmed_oracle(xy, trim=0.2) -> float:
    """Brute force: keep the ceil(80 %) positions nearest the median, largest pairwise distance among them."""
    xy = np.asarray(xy, float)[:, :2]
    d = np.linalg.norm(xy - np.median(xy, axis=0), axis=1)
    kept = xy[np.argsort(d, kind="stable")[: int(np.ceil(len(xy) * (1 - trim)))]]
    return max(np.linalg.norm(a - b) for a in kept for b in kept)


def test_a_few_stray_positions_do_not_make_a_parked_car_move():
    """A parked car seen 20 times where it stands and 3 times 12 m off (a partial view, background in its box):
    the plain diameter calls it moving, the trimmed one does not."""
    xy = np.vstack([np.random.default_rng(1).normal((10.0, 2.0), 0.3, (20, 2)), [[22.0, 2.0], [21.5, 2.5], [-2.0, 2.0]]])
    (track,) = build_tracks(observations(xy)).tracks
    assert motion_extent(np.column_stack([xy, np.zeros(len(xy))])) > 20.0
    assert track.state == PARKED and np.isclose(track.motion_m, trimmed_oracle(xy))


def test_position_noise_does_not_make_a_parked_car_move():
    rng = np.random.default_rng(0)
    xy = rng.normal((30.0, 4.0), 0.5, (400, 2))  # path length of this noise is hundreds of metres
    (track,) = build_tracks(observations(xy)).tracks
    assert track.state == PARKED and track.motion_m < 8.0
    assert np.isclose(motion_extent(np.column_stack([xy, np.zeros(len(xy))])),
                      max(np.linalg.norm(xy[:, None] - xy[None], axis=2).ravel()))


def test_keys_are_agent_instance_camera_and_order_does_not_matter():
    obs = (observations(line((0, 0), (20, 0), 10)) + observations(line((0, 5), (1, 5), 10), camera="left")
           + observations(line((0, 9), (30, 9), 10), agent="b") + observations(line((0, 9), (1, 9), 10), instance=6))
    labels = [DynamicObservation("a", "front", 5, 9.0, (20.5, 0.0, 0.0), "cyclist")]
    ts = build_tracks(obs + labels)
    assert {t.key for t in ts.tracks} == {("a", 5, "front"), ("a", 5, "left"), ("b", 5, "front"), ("a", 6, "front")}
    assert {t.key: t.label for t in ts.tracks}[("a", 5, "front")] == "car"  # majority label
    rng = np.random.default_rng(1)
    shuffled = build_tracks([obs[i] for i in rng.permutation(len(obs))] + labels)
    assert [(t.track_id, t.state, t.obs_ids) for t in shuffled.tracks] == [(t.track_id, t.state, t.obs_ids) for t in ts.tracks]
    assert ts.diagnostics["tracks"] == 4


def _polyline(*w, spacing=1.0):
    pts = [np.array(w[0], float)]
    for a, b in zip(w[:-1], w[1:]):
        n = int(np.hypot(b[0] - a[0], b[1] - a[1]) / spacing)
        pts += [np.array(a) + (np.array(b) - a) * t for t in np.linspace(0, 1, n + 1)[1:]]
    xy = np.array(pts)
    return np.column_stack([xy, np.zeros(len(xy))])


def test_tracks_link_to_the_nearest_road_or_intersection():
    roads = build_road_graph({"a": _polyline((0, -150), (0, 0), (200, 0), (200, 150))})
    assert len(roads.intersections) == 2 and len(roads.roads) == 3  # a through road between two dead-end legs
    (road,) = [k for k, r in roads.roads.items() if None not in r.ends]
    near_junction = {i: x for i, x in roads.intersections.items() if np.hypot(*x.position[:2]) < 10}
    obs = (observations(line((90, 3), (110, 3), 20), instance=1)  # along the road, 3 m off
           + observations(line((2, 2), (3, 2), 5), instance=2)  # at the first junction
           + observations(line((100, 80), (110, 80), 5), instance=3))  # 80 m away from everything
    links = {link.track_id[1]: link for link in link_tracks(build_tracks(obs), roads)}
    assert links[1].kind == "road" and links[1].target == road and 2.5 < links[1].distance_m < 3.5
    assert links[2].kind == "intersection" and links[2].target in near_junction
    assert 3 not in links


def test_tracks_and_points_link_to_dead_end_and_free_roads_or_the_intersection():
    from scenegraph.links import RoadLinker

    roads = build_road_graph({"l": _polyline((0, 0), (150, 0), (150, 150)),
                              "straight": _polyline((0, 400), (200, 400))})
    (junction,) = roads.intersections
    by_kind = {}
    for k, r in roads.roads.items():
        by_kind.setdefault(r.kind, []).append(k)
    (west,) = [k for k in by_kind["dead_end"] if roads.roads[k].polyline[-1, 0] < 10]
    (free,) = by_kind["free"]
    obs = (observations(line((40, -5), (60, -5), 20), instance=1)  # on the west leg: a dead end
           + observations(line((150, 2), (151, 2), 5), instance=2)  # at the corner
           + observations(line((90, 396), (110, 396), 20), instance=3))  # on the street with no intersection
    links = {link.track_id[1]: link for link in link_tracks(build_tracks(obs), roads)}
    assert (links[1].kind, links[1].target) == ("road", west) and 4.5 < links[1].distance_m < 5.5
    assert (links[2].kind, links[2].target) == ("intersection", junction)
    assert (links[3].kind, links[3].target) == ("road", free)
    points = RoadLinker(roads).link([(50, -5, 0), (150, 2, 0), (100, 396, 0)])  # static objects: the same rule
    assert [(p.kind, p.target) for p in points] == [("road", west), ("intersection", junction), ("road", free)]
