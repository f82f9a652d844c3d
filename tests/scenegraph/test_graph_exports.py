"""Issue 17, item 1 (part): the scene graph out, as Spark-DSG (read back with spark_dsg.DynamicSceneGraph.load) and
for networkx (node-link JSON and GraphML, read back with networkx); counts, positions, labels, boxes and edges
checked against the store's own as-of reads, now and at an earlier revision."""
from __future__ import annotations

import json
import subprocess
import sys

import networkx as nx
import numpy as np
import pytest

from graph_store import open_store
from urbansg.core.records import Box3

spark_dsg = pytest.importorskip("spark_dsg", reason="spark-dsg is installed by make setup (the [export] extra)")


def _city(url: str) -> tuple[int, int]:
    """Two revisions: intersections, a road, objects on it, two agents' keyframes, a track; then one object moves
    and one is deleted. (first revision, last revision)"""
    with open_store(url) as store:
        with store.graph_revision("observation", "seed") as g:
            a = g.create_node("road", "intersection", position=(0, 0, 0), label="intersection")
            b = g.create_node("road", "intersection", position=(80, 0, 0), label="intersection")
            road = g.create_node("road", "road", position=(40, 0, 0), label="road",
                                 attributes={"ends": [1, 2], "length_m": 80.0})
            g.add_edge(road, a, "road_from")
            g.add_edge(road, b, "road_to")
            trees = [g.create_node("static", "tree", position=(10.0 * i, 6.0, 0.5), label="tree",
                                   box=Box3((10.0 * i, 6.0, 2.0), (1.5, 1.5, 4.0), (0.9238795, 0, 0, 0.3826834)))
                     for i in range(1, 4)]
            sign = g.create_node("static", "traffic sign", position=(50.0, -5.0, 1.0), label="traffic sign")
            for node in (*trees, sign):
                g.add_edge(node, road, "on")
            keyframes = []
            for agent in ("car1", "car2"):
                for seq in range(2):
                    keyframes.append(g.create_node("map", "keyframe", position=(5.0 * seq, 1.0, 0.0), label="keyframe",
                                                   attributes={"agent_id": agent, "seq": seq, "stamp": 100.0 + seq,
                                                               "quaternion_xyzw": [0, 0, 0, 1]}))
            g.add_edge(keyframes[0], keyframes[1], "odometry")
            g.add_edge(keyframes[2], keyframes[3], "odometry")
            g.add_edge(keyframes[3], keyframes[0], "loop")
            g.create_node("dynamic", "car", position=(30, 2, 0), label="car",
                          attributes={"parked": True, "first_stamp": 100.0, "last_stamp": 101.5})
        first = store.current_graph_revision()
        with store.graph_revision("pose_revision", "2") as g:
            g.retransform_node(trees[0], position=(11.0, 6.5, 0.5))
            g.delete_node(sign)
        return first, store.current_graph_revision()


def _export(url: str, what: str, out, *extra: str) -> str:
    done = subprocess.run([sys.executable, "-m", "urbansg.cli", "export", what, "--db", url, "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.mark.parametrize("as_of", ["first", "current"])
def test_the_dsg_file_loads_with_spark_dsg_and_matches_the_store(store_url, tmp_path, as_of):
    first, last = _city(store_url)
    revision = first if as_of == "first" else last
    out = tmp_path / "graph.json"
    _export(store_url, "dsg", out, "--as-of", str(revision))
    with open_store(store_url) as store:
        nodes, edges = store.nodes_as_of(revision), store.edges_as_of(revision)
    graph = spark_dsg.DynamicSceneGraph.load(str(out))
    loaded = {n.attributes.metadata.get()["urbansg_node_id"]: n for n in graph.nodes}
    assert sorted(loaded) == sorted(n.node_id for n in nodes)
    assert graph.num_edges() == len(edges)
    for node in nodes:
        got = loaded[node.node_id]
        np.testing.assert_allclose(got.attributes.position, node.position)
        meta = got.attributes.metadata.get()
        assert (meta["layer"], meta["kind"], meta["label"], meta["version"]) == \
            (node.layer, node.kind, node.label, node.version)
        if node.layer in ("static", "dynamic"):
            assert got.attributes.name == node.label
        if node.box is not None:
            np.testing.assert_allclose(got.attributes.bounding_box.dimensions, node.box.size, rtol=1e-6)
            np.testing.assert_allclose(got.attributes.bounding_box.world_P_center, node.box.center, rtol=1e-6)
    layer_of = {n.node_id: str(loaded[n.node_id].layer) for n in nodes}
    assert {layer_of[n.node_id] for n in nodes if n.layer == "static"} == {"2"}
    assert {layer_of[n.node_id] for n in nodes if n.layer == "road"} == {"3"}
    assert {layer_of[n.node_id] for n in nodes if n.layer == "map"} == {"2[97]", "2[98]"}  # partitions 'a', 'b'
    kinds = sorted(e.info.metadata.get()["kind"] for e in graph.edges)
    assert kinds == sorted(e.kind for e in edges)
    assert graph.metadata.get()["urbansg"]["revision"] == revision


@pytest.mark.parametrize("fmt", ["node-link", "graphml"])
def test_the_networkx_exports_read_back_with_networkx(store_url, tmp_path, fmt):
    _, last = _city(store_url)
    out = tmp_path / f"graph.{fmt}"
    _export(store_url, "graph", out, "--format", fmt)
    graph = nx.read_graphml(out, node_type=int) if fmt == "graphml" else \
        nx.node_link_graph(json.loads(out.read_text()), edges="edges")
    with open_store(store_url) as store:
        nodes, edges = store.nodes_as_of(None), store.edges_as_of(None)
    assert sorted(graph.nodes) == sorted(n.node_id for n in nodes)
    assert graph.number_of_edges() == len(edges)
    for node in nodes:
        data = graph.nodes[node.node_id]
        assert (data["layer"], data["label"], data["x"], data["y"]) == (node.layer, node.label, *node.position[:2])
        assert json.loads(data["attributes"]) == node.attributes
    assert sorted(k for *_, k in graph.edges(data="kind")) == sorted(e.kind for e in edges)


def test_an_unknown_revision_is_one_line(store_url, tmp_path):
    _city(store_url)
    done = subprocess.run([sys.executable, "-m", "urbansg.cli", "export", "dsg", "--db", store_url, "--out",
                           str(tmp_path / "g.json"), "--as-of", "99"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--as-of" in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_an_exported_dsg_imports_into_another_store_as_a_prior_map(store_url, tmp_path):
    """export dsg (from either backend), then import dsg into a fresh store: the objects and places come back
    (labels, positions, boxes, edges among them) in one revision caused by 'import'; keyframes are left out; the
    builder leaves them alone."""
    from graph_store.migrate import upgrade_to_head
    from scenegraph.builder import SceneGraphBuilder

    _city(store_url)
    out = tmp_path / "graph.json"
    _export(store_url, "dsg", out)
    target_url = f"duckdb:///{tmp_path / 'prior.duckdb'}"
    upgrade_to_head(target_url)
    done = subprocess.run([sys.executable, "-m", "urbansg.cli", "import", "dsg", str(out), "--agent", "prior1",
                           "--db", target_url], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    with open_store(store_url) as source:
        wanted = {(n.layer, n.kind, n.label, n.position) for n in source.nodes_as_of(None) if n.layer != "map"}
        boxes = sorted(n.box.size for n in source.nodes_as_of(None) if n.box is not None)
        wanted_edges = sorted(e.kind for e in source.edges_as_of(None)
                              if e.kind in ("on", "road_from", "road_to"))
    with open_store(target_url) as store:
        nodes = store.nodes_as_of(None)
        got = {(n.layer, n.kind, n.label, tuple(round(v, 9) for v in n.position)) for n in nodes}
        assert got == {(a, b, c, tuple(round(v, 9) for v in p)) for a, b, c, p in wanted}
        assert sorted(tuple(round(v, 5) for v in n.box.size) for n in nodes if n.box is not None) == \
            sorted(tuple(round(v, 5) for v in b) for b in boxes)
        assert all(n.attributes["imported"] and n.attributes["prior_agent"] == "prior1" for n in nodes)
        assert sorted(e.kind for e in store.edges_as_of(None)) == wanted_edges
        (revision,) = store.graph_revisions()
        assert revision.cause_kind == "import" and revision.cause_ref == "prior1:graph.json"
        assert "prior1" in {a.agent_id for a in store.list_agents()}
        SceneGraphBuilder(store).step()  # nothing of the builder's to do, and the prior map stays as it is
        assert {(n.node_id, n.version) for n in store.nodes_as_of(None)} == {(n.node_id, n.version) for n in nodes}


def test_importing_a_file_that_is_not_a_dsg_is_one_line(store_url, tmp_path):
    bad = tmp_path / "notes.json"
    bad.write_text('{"hello": 1}')
    done = subprocess.run([sys.executable, "-m", "urbansg.cli", "import", "dsg", str(bad), "--agent", "p",
                           "--db", store_url], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "not a Spark-DSG file" in done.stderr and len(done.stderr.strip().splitlines()) == 1
