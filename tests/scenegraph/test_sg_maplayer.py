"""The map layer: keyframe nodes at their applied poses with semantic summaries, odometry and loop edges
(pure functions against numpy/scipy oracles; the builder against a real store on both backends)."""
from __future__ import annotations

import hashlib

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from urbansg.core.classes import CAR, CLASS_NAMES, POLE, ROAD, pack_labels
from urbansg.core.records import AgentTransformRecord, KeyframePoseRecord, KeyframeRecord
from graph_store.slam_tables import commit_slam_batch
from urbansg.core.records import LoopEdge, NodeVersion
from scenegraph.builder import SceneGraphBuilder
from scenegraph.maplayer import KeyframeInfo, keyframe_fields, neighbours, pose_of_node, semantic_cloud, semantic_histogram
from sg_store_data import ingest, pose, publish


@given(st.lists(st.sampled_from([0, CAR, ROAD, POLE]), min_size=1, max_size=200), st.integers(0, 1000))
def test_semantic_histogram_counts_classes_ignoring_instances(classes, instance):
    labels = pack_labels(np.array(classes), np.full(len(classes), instance)).astype("<u4").tobytes()
    expected = {CLASS_NAMES[c]: classes.count(c) for c in set(classes)}
    assert semantic_histogram(labels) == expected
    assert semantic_histogram(None) == {}


@settings(max_examples=50)
@given(st.integers(0, 2**31 - 1))
def test_keyframe_node_round_trips_the_pose(seed):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-500, 500, 3)
    position, attributes = keyframe_fields(KeyframeInfo(("a", 3), 1.5, 10, {"car": 4}), T)
    stored = NodeVersion(1, "map", "keyframe", 1, 1, None, "keyframe", position, None, attributes)
    assert np.allclose(pose_of_node(position, stored.typed), T, atol=1e-9)
    assert (attributes["agent_id"], attributes["seq"], attributes["semantic_points"]) == ("a", 3, {"car": 4})


@given(st.lists(st.integers(0, 100), unique=True, max_size=20), st.integers(0, 100))
def test_neighbours_are_the_closest_seqs_below_and_above(seqs, seq):
    seqs = sorted(s for s in seqs if s != seq)
    below, above = neighbours(seqs, seq)
    assert below == max((s for s in seqs if s < seq), default=None)
    assert above == min((s for s in seqs if s > seq), default=None)


def test_semantic_cloud_transforms_points_and_keeps_their_classes():
    rng = np.random.default_rng(4)
    scans, expected = [], []
    for k in range(3):
        T = pose(10.0 * k, -3.0 * k, 0.3 * k)
        xyz = rng.normal(0, 5, (50, 3))
        xyzi = np.hstack([xyz, np.zeros((50, 1))]).astype("<f4")
        classes = rng.choice([CAR, ROAD], 50)
        scans.append((T, xyzi.tobytes(), pack_labels(classes, np.zeros(50)).astype("<u4").tobytes()))
        expected.append(((T[:3, :3] @ xyzi[:, :3].astype(np.float64).T).T + T[:3, 3], classes))
    world, cls = semantic_cloud(scans)
    assert np.allclose(world, np.vstack([e[0] for e in expected])) and (cls == np.concatenate([e[1] for e in expected])).all()
    thinned, thinned_cls = semantic_cloud(scans, voxel_m=2.0)
    first_of_cell = {}  # brute force: the first point of each (voxel, class)
    for p, c in zip(world, cls):
        first_of_cell.setdefault((*np.floor(p / 2.0).astype(int), int(c)), (tuple(p), int(c)))
    assert sorted(zip(map(tuple, thinned), thinned_cls.tolist())) == sorted(first_of_cell.values())


def labelled_keyframes(agent: str, seqs, classes=(CAR, ROAD, ROAD)) -> list[KeyframeRecord]:
    n = len(classes)
    scan = np.zeros((n, 4), dtype="<f4").tobytes()
    labels = pack_labels(np.array(classes), np.zeros(n)).astype("<u4").tobytes()
    return [KeyframeRecord(agent, s, 1.7e9 + s, np.eye(4), n, scan, labels,
                           hashlib.sha256(f"{agent}/{s}/labelled".encode()).hexdigest()) for s in seqs]


def map_nodes(store, revision=None) -> dict[tuple, object]:
    return {(n.attributes["agent_id"], n.attributes["seq"]): n for n in store.nodes_as_of(revision, layer="map")}


def map_graph(store, kind: str) -> nx.DiGraph:
    key_of = {n.node_id: k for k, n in map_nodes(store).items()}
    g = nx.DiGraph()
    g.add_nodes_from(key_of.values())
    g.add_edges_from((key_of[e.source], key_of[e.target]) for e in store.edges_as_of() if e.kind == kind)
    return g


def publish_with_loop(store, poses: dict, target: tuple, source: tuple) -> int:
    agents = sorted({a for a, _ in poses})
    edge = LoopEdge(0, target[0], target[1], source[0], source[1], np.eye(4), "scancontext", 0.1, 0.5, 0.9, True, 1)
    return commit_slam_batch(store, "loop", [AgentTransformRecord(a, f"map-{a}", np.eye(4)) for a in agents],
                             [KeyframePoseRecord(a, s, T) for (a, s), T in sorted(poses.items())], {}, [], [edge])


def test_builder_keeps_keyframe_nodes_odometry_chains_and_loops(store):
    for a in ("a1", "a2"):
        store.register_agent(a)
    ingest(store, labelled_keyframes("a1", [0, 1, 2, 3]) + labelled_keyframes("a2", [0, 1]))
    builder = SceneGraphBuilder(store)
    publish(store, {("a1", 0): pose(0, 0), ("a1", 2): pose(20, 0), ("a1", 3): pose(30, 0)})  # seq 1 comes later
    first = builder.step()
    assert first.map_events == {"create": 3} and first.events == {}
    assert set(map_graph(store, "odometry").edges) == {(("a1", 0), ("a1", 2)), (("a1", 2), ("a1", 3))}
    publish(store, {("a1", 1): pose(10, 0), ("a2", 0): pose(500, 0), ("a2", 1): pose(510, 0)})
    builder.step()
    odometry = map_graph(store, "odometry")
    expected = nx.DiGraph([(("a1", 0), ("a1", 1)), (("a1", 1), ("a1", 2)), (("a1", 2), ("a1", 3)), (("a2", 0), ("a2", 1))])
    assert set(odometry.edges) == set(expected.edges)  # 0 -> 2 replaced by 0 -> 1 -> 2
    assert all(nx.is_directed_acyclic_graph(odometry.subgraph(c)) and len(c) - 1 == odometry.subgraph(c).size()
               for c in nx.weakly_connected_components(odometry))  # one chain per agent
    nodes = map_nodes(store)
    assert nodes[("a1", 1)].position == pytest.approx((10.0, 0.0, 0.0))
    assert nodes[("a1", 1)].attributes["semantic_points"] == {"car": 1, "road": 2}
    before_join = store.current_graph_revision()

    # the SLAM worker joins a2 to a1 with a loop a1/3 <- a2/0, moving both of a2's keyframes
    publish_with_loop(store, {("a2", 0): pose(31, 0), ("a2", 1): pose(41, 0)}, ("a1", 3), ("a2", 0))
    joined = builder.step()
    assert joined.map_events == {"retransform": 2}
    loops = map_graph(store, "loop")
    assert set(loops.edges) == {(("a2", 0), ("a1", 3))}
    (loop,) = [e for e in store.edges_as_of() if e.kind == "loop"]
    assert loop.attributes["inter_agent"] is True and loop.attributes["kind"] == "scancontext"
    assert map_nodes(store)[("a2", 1)].position == pytest.approx((41.0, 0.0, 0.0))
    assert map_nodes(store, before_join)[("a2", 1)].position == pytest.approx((510.0, 0.0, 0.0))  # as of before
    assert SceneGraphBuilder(store).step().revisions == ()  # a restart finds the same nodes and edges


def test_semantic_map_export_places_each_scan_at_its_node_pose(store, tmp_path):
    import open3d as o3d

    from scenegraph.map_export import CLASS_COLOURS, export_semantic_map

    store.register_agent("a1")
    ingest(store, labelled_keyframes("a1", [0, 1]))
    publish(store, {("a1", 0): pose(0, 0), ("a1", 1): pose(10, 5, 0.5)})
    SceneGraphBuilder(store).step()
    result = export_semantic_map(store, tmp_path / "map.ply", voxel_m=None)
    assert (result.keyframes, result.points, result.classes) == (2, 6, {CAR: 2, ROAD: 4})
    cloud = o3d.io.read_point_cloud(str(result.path))  # an independent PLY reader
    points = np.asarray(cloud.points)
    assert sorted(map(tuple, points.round(4))) == sorted([(0.0, 0.0, 0.0)] * 3 + [(10.0, 5.0, 0.0)] * 3)
    assert {tuple((np.asarray(cloud.colors)[i] * 255).round().astype(int)) for i in range(6)} == \
        {CLASS_COLOURS[CAR], CLASS_COLOURS[ROAD]}


@pytest.mark.parametrize("suffix", ["pcd", "ply", "las"])
def test_semantic_map_formats_read_back_with_their_own_libraries(store, tmp_path, suffix):
    """PCD through Open3D's tensor I/O and PLY read back by it, LAS by laspy: positions and the class of every point."""
    from scenegraph.map_export import ASPRS, export_semantic_map

    store.register_agent("a1")
    ingest(store, labelled_keyframes("a1", [0, 1]))
    publish(store, {("a1", 0): pose(0, 0), ("a1", 1): pose(10, 5, 0.5)})
    SceneGraphBuilder(store).step()
    result = export_semantic_map(store, tmp_path / f"map.{suffix}", voxel_m=None)
    if suffix == "las":
        laspy = pytest.importorskip("laspy", reason="laspy is installed by make setup (the [export] extra)")
        las = laspy.read(str(result.path))
        points, classes = np.column_stack([las.x, las.y, las.z]), np.asarray(las.semantic_kitti)
        assert list(las.classification) == [ASPRS.get(int(c), 1) for c in classes]
    else:
        import open3d as o3d

        cloud = o3d.t.io.read_point_cloud(str(result.path))
        points, classes = cloud.point.positions.numpy(), cloud.point.label.numpy().ravel()
    got = sorted(zip(map(tuple, np.asarray(points).round(3)), classes.tolist()))
    want = sorted([((0.0, 0.0, 0.0), c) for c in (CAR, ROAD, ROAD)] + [((10.0, 5.0, 0.0), c) for c in (CAR, ROAD, ROAD)])
    assert got == want


def test_semantic_map_refuses_an_unknown_suffix(store, tmp_path):
    from scenegraph.map_export import export_semantic_map
    from urbansg.core.errors import ValidationError

    with pytest.raises(ValidationError, match=r"\.ply, \.pcd, \.las"):
        export_semantic_map(store, tmp_path / "map.xyz", voxel_m=None)
