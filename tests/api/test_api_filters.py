"""FindNodes filters on both backends, each against a brute-force answer over all node versions (numpy), and
as-of answers against snapshots of the graph taken right after each revision (the replay oracle)."""
from __future__ import annotations

import numpy as np
import pytest

from api.queries import NodeQuery, find_nodes
from api.text_embedding import shared_embedder, similarity
from api_city import segment_distance
from urbansg.core.errors import NotFoundError, ValidationError


@pytest.fixture
def store(city_store):
    return city_store[0]


@pytest.fixture
def city(city_store):
    return city_store[1]


def ids(result) -> list[int]:
    return [m.node.node_id for m in result.matches]


def brute_ids(city, mask) -> list[int]:
    return sorted(int(i) for i in city.versions["node_id"][mask])


def test_spatial_filters_match_brute_force(store, city):
    v = city.versions
    rng = np.random.default_rng(1)
    for revision in (None, *city.revisions[:-1]):
        live = city.live(revision)
        for _ in range(3):
            cx, cy, r = *rng.uniform(0, 100, 2), rng.uniform(5, 40)
            d = np.hypot(v["x"] - cx, v["y"] - cy)
            got = find_nodes(store, NodeQuery(near=(cx, cy), radius=r, revision=revision))
            assert sorted(ids(got)) == brute_ids(city, live & (d <= r))
            assert [m.distance for m in got.matches] == sorted(m.distance for m in got.matches)
            assert np.allclose([m.distance for m in got.matches], np.sort(d[live & (d <= r)]))
            k = int(rng.integers(1, 15))
            knn = find_nodes(store, NodeQuery(near=(cx, cy), k=k, revision=revision))
            order = np.argsort(d[live], kind="stable")
            assert np.allclose([m.distance for m in knn.matches], d[live][order][:k])
            assert len(knn.matches) == k
            x0, y0 = rng.uniform(-10, 60, 2)
            box = (x0, y0, x0 + rng.uniform(5, 50), y0 + rng.uniform(5, 50))
            inside = (v["x"] >= box[0]) & (v["x"] <= box[2]) & (v["y"] >= box[1]) & (v["y"] <= box[3])
            assert ids(find_nodes(store, NodeQuery(box=box, revision=revision))) == brute_ids(city, live & inside)


def test_near_road_and_intersection(store, city):
    v = city.versions
    live = city.live(None)
    positions = {int(n): (x, y) for n, x, y in zip(v["node_id"][live], v["x"][live], v["y"][live])}
    for road, (a, b) in list(city.roads.items())[:2]:
        d = segment_distance(v["x"][live], v["y"][live], positions[a], positions[b])
        got = find_nodes(store, NodeQuery(near_node=road, node_distance=6.0))
        expect = sorted(int(n) for n in v["node_id"][live][d <= 6.0 + 1e-6])
        assert sorted(ids(got)) == expect and len(expect) > 3
        assert np.allclose([m.distance for m in got.matches], np.sort(d[d <= 6.0 + 1e-6]), atol=1e-3)
    node = city.intersections[0]
    d = np.hypot(v["x"][live] - positions[node][0], v["y"][live] - positions[node][1])
    got = find_nodes(store, NodeQuery(near_node=node, node_distance=15.0))
    assert sorted(ids(got)) == sorted(int(n) for n in v["node_id"][live][d <= 15.0])
    with pytest.raises(NotFoundError, match="near_node"):
        find_nodes(store, NodeQuery(near_node=10**9))


def test_as_of_matches_replay_and_combined_filters(store, city):
    for revision, snapshot in city.snapshots.items():
        got = find_nodes(store, NodeQuery(revision=revision, limit=10_000))
        assert got.revision == revision
        assert {m.node.node_id: (m.node.version, m.node.position[0], m.node.position[1], m.node.label)
                for m in got.matches} == snapshot
        at_time = find_nodes(store, NodeQuery(at_time=city.created_at[revision], limit=10_000))
        assert at_time.revision == revision and sorted(ids(at_time)) == sorted(snapshot)
    v = city.versions
    revision = city.revisions[1]
    live = city.live(revision)
    d = np.hypot(v["x"] - 50, v["y"] - 40)
    mask = live & (d <= 45) & (v["layer"] == "static") & (v["label"] == "tree") & (v["x"] >= 20)
    got = find_nodes(store, NodeQuery(near=(50, 40), radius=45, layer="static", label="tree",
                                      box=(20, -100, 200, 200), revision=revision))
    assert sorted(ids(got)) == brute_ids(city, mask) and mask.sum() > 0
    assert all(m.node.valid_to is None and m.node.valid_from <= revision for m in got.matches)


def test_text_filter_combines_with_space_and_knn(store, city):
    v = city.versions
    live = city.live(None)
    labels = sorted(set(v["label"][live]))
    scores = dict(zip(labels, similarity(shared_embedder(), "traffic signal", labels)))
    score = np.array([scores[label] for label in v["label"]])
    d = np.hypot(v["x"] - 50, v["y"] - 40)
    mask = live & (d <= 40) & (score >= 0.6)
    got = find_nodes(store, NodeQuery(near=(50, 40), radius=40, text="traffic signal", min_score=0.6))
    assert sorted(ids(got)) == brute_ids(city, mask) and mask.sum() > 0
    assert {m.node.label for m in got.matches} <= {"traffic light", "traffic sign"}
    assert np.allclose([m.text_score for m in got.matches], [scores[m.node.label] for m in got.matches], atol=1e-5)
    knn = find_nodes(store, NodeQuery(near=(50, 40), k=3, text="traffic signal", min_score=0.6))
    candidates = np.where(live & (score >= 0.6))[0]
    assert np.allclose([m.distance for m in knn.matches], np.sort(d[candidates])[:3])
    ranked = find_nodes(store, NodeQuery(text="parked vehicle", min_score=0.3, limit=10_000))
    assert ranked.matches[0].node.label == "car"  # best text match first without a reference point
    assert [m.text_score for m in ranked.matches] == sorted((m.text_score for m in ranked.matches), reverse=True)


@pytest.mark.parametrize("query, field", [
    (NodeQuery(near=(0, 0), radius=-1.0), "radius"), (NodeQuery(radius=5.0), "radius"),
    (NodeQuery(near=(0, 0), k=0), "k"), (NodeQuery(box=(10, 0, 0, 10)), "box"),
    (NodeQuery(text="x", min_score=1.5), "min_score"), (NodeQuery(near=(float("nan"), 0), radius=1), "near"),
    (NodeQuery(revision=1, at_time=5.0), "revision"), (NodeQuery(limit=0), "limit"),
    (NodeQuery(near_node=3, node_distance=-2), "node_distance"),
])
def test_invalid_arguments_name_the_field(store, query, field):
    with pytest.raises(ValidationError) as error:
        find_nodes(store, query)
    assert error.value.field == field


def test_k_nearest_breaks_ties_by_node_id(empty_store_url):
    """Nodes at exactly the same distance: the k nearest are the ones with the smallest ids, in id order (on
    PostgreSQL the k-th distance comes from a GiST walk and the ties within it are all read back)."""
    from graph_store import open_store
    from graph_store.migrate import upgrade_to_head

    upgrade_to_head(empty_store_url)
    with open_store(empty_store_url) as store:
        with store.graph_revision("test") as g:
            ring = [g.create_node("static", "pole", position=p, label="pole")
                    for p in ((0.0, 10.0, 0.0), (10.0, 0.0, 0.0), (0.0, -10.0, 0.0), (-10.0, 0.0, 0.0))]
            near = g.create_node("static", "pole", position=(1.0, 0.0, 0.0), label="pole")
            far = g.create_node("static", "pole", position=(30.0, 0.0, 0.0), label="pole")
        first = g.revision
        with store.graph_revision("test") as g:
            g.retransform_node(far, position=(31.0, 0.0, 0.0))
        for revision in (None, first):  # current, and as of the first revision (graph_node_versions)
            got = find_nodes(store, NodeQuery(near=(0.0, 0.0), k=3, revision=revision))
            assert ids(got) == [near, *sorted(ring)[:2]]
            assert [m.distance for m in got.matches] == [1.0, 10.0, 10.0]
