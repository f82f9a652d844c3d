"""graph_current_nodes (migration 0005) on both backends: exactly the current versions after random sequences of
creates / updates / deletes / merges / splits through the real revision writer, before and after compaction;
spatial answers against brute force; migration 0005 over existing data; a process killed mid-transaction."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from api.queries import NodeQuery, find_nodes
from graph_store import current_nodes, open_store
from graph_store.migrate import downgrade_engine, upgrade_engine
from urbansg.core.records import Box3

LABELS = ("tree", "traffic sign", "traffic light", "car", "pole")
LAYERS = ("static", "dynamic", "road")
BOX = ", ".join(f"v.box_{n}" for n in ("cx", "cy", "cz", "sx", "sy", "sz", "qw", "qx", "qy", "qz"))


def current_from_versions(store) -> list[tuple]:
    """The oracle: the current versions joined with their nodes, straight from graph_node_versions."""
    return _rows(store, f"SELECT v.node_id, v.version, v.valid_from, n.layer, n.kind, v.label, v.x, v.y, v.z, {BOX}, "
                        "v.attributes FROM graph_node_versions v JOIN graph_nodes n ON n.node_id = v.node_id "
                        "WHERE v.valid_to IS NULL")


def current_table(store) -> list[tuple]:
    return _rows(store, f"SELECT v.node_id, v.version, v.valid_from, v.layer, v.kind, v.label, v.x, v.y, v.z, {BOX}, "
                        "v.attributes FROM graph_current_nodes v")


def _rows(store, sql: str) -> list[tuple]:
    with store.read() as conn:
        rows = conn.exec_driver_sql(sql).all()
    # sorted with duplicates kept: a node present twice would show
    return sorted((*r[:-1], json.dumps(r[-1] if isinstance(r[-1], dict) else json.loads(r[-1]), sort_keys=True))
                  for r in rows)


def random_revision(g, rng: np.random.Generator, alive: set[int]) -> None:
    """One revision of random changes through the writer's verbs (the rules of GraphRevisionWriter respected)."""
    touched: set[int] = set()
    for _ in range(int(rng.integers(0, 12))):
        layer = LAYERS[rng.integers(len(LAYERS))]
        label = LABELS[rng.integers(len(LABELS))]
        box = Box3(tuple(rng.uniform(-50, 150, 3)), (1.0, 1.0, 2.0)) if rng.random() < 0.4 else None
        node = g.create_node(layer, label, position=tuple(rng.uniform(-50, 150, 3)), label=label, box=box,
                             attributes={"n": int(rng.integers(100))})
        if rng.random() < 0.2:  # changed again in the revision that created it
            g.update_node(node, position=tuple(rng.uniform(-50, 150, 3)))
        touched.add(node)
    pool = sorted(alive)
    for node in (int(n) for n in rng.permutation(pool)[: int(rng.integers(0, 15))]):
        if node in touched:
            continue
        action = rng.random()
        if action < 0.35:
            g.retransform_node(node, position=tuple(rng.uniform(-50, 150, 3)))
        elif action < 0.55:
            g.update_node(node, label=LABELS[rng.integers(len(LABELS))], attributes={"u": float(rng.random())})
            if rng.random() < 0.3:  # a second change of the same node in one revision
                g.update_node(node, box=Box3((0.0, 0.0, 0.0), (2.0, 2.0, 2.0)))
        elif action < 0.7:
            g.delete_node(node)
        elif action < 0.85:
            others = [int(n) for n in pool if n != node and n not in touched][: int(rng.integers(1, 3))]
            if not others:
                continue
            g.merge_nodes(node, others, position=tuple(rng.uniform(-50, 150, 3)))
            touched.update(others)
        else:
            parts = g.split_node(node, [{"position": tuple(rng.uniform(-50, 150, 3))}
                                        for _ in range(int(rng.integers(2, 4)))])
            touched.update(parts)
        touched.add(node)


def live_nodes(store) -> set[int]:
    with store.read() as conn:
        return {r[0] for r in conn.exec_driver_sql("SELECT node_id FROM graph_node_versions WHERE valid_to IS NULL")}


def brute_force_checks(store, rng: np.random.Generator) -> None:
    """radius / box / k nearest / layer answers on the current table equal numpy over the current versions."""
    rows = current_from_versions(store)
    ids = np.array([r[0] for r in rows], dtype=np.int64)
    x, y = np.array([r[6] for r in rows], float), np.array([r[7] for r in rows], float)
    layer = np.array([r[3] for r in rows], dtype=object)
    for _ in range(4):
        cx, cy, radius = *rng.uniform(-20, 120, 2), float(rng.uniform(5, 60))
        d = np.hypot(x - cx, y - cy)
        got = find_nodes(store, NodeQuery(near=(cx, cy), radius=radius, limit=100_000))
        assert sorted(m.node.node_id for m in got.matches) == sorted(ids[d <= radius].tolist())
        assert np.allclose([m.distance for m in got.matches], np.sort(d[d <= radius]))
        k = int(rng.integers(1, 10))
        knn = find_nodes(store, NodeQuery(near=(cx, cy), k=k))
        assert np.allclose([m.distance for m in knn.matches], np.sort(d)[:k])
        x0, y0 = rng.uniform(-40, 100, 2)
        box = (x0, y0, x0 + rng.uniform(5, 80), y0 + rng.uniform(5, 80))
        inside = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
        assert [m.node.node_id for m in find_nodes(store, NodeQuery(box=box, limit=100_000)).matches] == \
            sorted(ids[inside].tolist())
        static = find_nodes(store, NodeQuery(near=(cx, cy), radius=radius, layer="static", limit=100_000))
        assert sorted(m.node.node_id for m in static.matches) == sorted(ids[(d <= radius) & (layer == "static")].tolist())
        # layer and kind come from the current table: they must be the node's
        by_id = {r[0]: r for r in rows}
        assert all((m.node.layer, m.node.kind, m.node.version, m.node.label) ==
                   (by_id[m.node.node_id][3], by_id[m.node.node_id][4], by_id[m.node.node_id][1],
                    by_id[m.node.node_id][5]) and m.node.valid_to is None for m in got.matches)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_current_table_equals_current_versions_through_the_writer(store, seed):
    rng = np.random.default_rng(seed)
    with store.graph_revision("observation", "seed") as g:
        for _ in range(40):
            g.create_node("static", "tree", position=tuple(rng.uniform(-50, 150, 3)), label="tree")
    for step in range(25):
        with store.graph_revision("pose_revision", f"step {step}") as g:
            random_revision(g, rng, live_nodes(store))
        assert current_table(store) == current_from_versions(store), f"after revision {g.revision}"
    before = current_table(store)
    brute_force_checks(store, rng)
    tail, total = store.current_nodes_tail()
    assert total == len(before) and 0 < tail <= total
    rewritten = store.compact_current_nodes(force=True)
    assert current_table(store) == before == current_from_versions(store)
    if store.dialect == "duckdb":
        assert rewritten == total and store.current_nodes_tail() == (0, total)
    else:  # the GiST index answers on PostgreSQL: nothing is rewritten
        assert rewritten == 0 and store.current_nodes_tail() == (tail, total)
    brute_force_checks(store, rng)
    # writes after a compaction keep it exact too (they append a new tail)
    with store.graph_revision("pose_revision", "after compaction") as g:
        random_revision(g, rng, live_nodes(store))
    assert current_table(store) == current_from_versions(store)
    brute_force_checks(store, rng)


def scatter_trees(store, rng: np.random.Generator, n: int, extent_m: float) -> None:
    """One revision creating ``n`` trees uniformly over an ``extent_m`` square."""
    with store.graph_revision("observation", "grid") as g:
        for _ in range(n):
            g.create_node("static", "tree", position=(*rng.uniform(0, extent_m, 2), 0.0), label="tree")


def test_compaction_writes_hilbert_order_and_only_when_the_tail_has_grown(duckdb_url):
    from graph_store.migrate import upgrade_to_head

    upgrade_to_head(duckdb_url)
    rng = np.random.default_rng(5)
    with open_store(duckdb_url) as store:
        scatter_trees(store, rng, 3000, 1000.0)
        assert store.current_nodes_tail() == (3000, 3000)
        with store.read() as conn:
            assert current_nodes.needs_compaction(conn)
            order = current_nodes.hilbert_order(conn).rsplit(", ", 1)[0]  # without the node_id tie-break
            hilbert = lambda: [r[0] for r in conn.exec_driver_sql(  # noqa: E731 - in physical (rowid) order
                f"SELECT {order} FROM graph_current_nodes ORDER BY rowid").all()]
            assert hilbert() != sorted(hilbert())  # written in creation (random) order
        assert store.compact_current_nodes() == 3000
        with store.read() as conn:
            assert hilbert() == sorted(hilbert())
            assert not current_nodes.needs_compaction(conn)
        assert store.compact_current_nodes() == 0  # nothing to do: no tail
        with store.graph_revision("pose_revision", "few") as g:
            for node in range(1, 11):
                g.retransform_node(node, position=(1.0, 2.0, 0.0))
        assert store.current_nodes_tail() == (10, 3000)
        assert store.compact_current_nodes() == 0  # a small tail is not worth a rewrite


def test_migration_0005_builds_the_table_from_existing_data(store):
    rng = np.random.default_rng(11)
    with store.graph_revision("observation", "seed") as g:
        for _ in range(60):
            g.create_node(LAYERS[rng.integers(3)], "pole", position=tuple(rng.uniform(0, 100, 3)), label="pole")
    for step in range(6):
        with store.graph_revision("pose_revision", f"step {step}") as g:
            random_revision(g, rng, live_nodes(store))
    queries = [NodeQuery(near=(50, 50), radius=30), NodeQuery(near=(20, 70), k=7), NodeQuery(box=(0, 0, 60, 40)),
               NodeQuery(layer="static", limit=10_000), NodeQuery(near=(50, 50), radius=40, revision=3)]
    answers = [find_nodes(store, q) for q in queries]
    expected = current_from_versions(store)
    assert downgrade_engine(store.engine, "0004") == "0004"
    with store.read() as conn:
        assert conn.exec_driver_sql("SELECT count(*) FROM information_schema.tables "
                                    "WHERE table_name = 'graph_current_nodes'").scalar() == 0
    assert upgrade_engine(store.engine, "0005") == "0005"
    assert current_table(store) == expected
    assert store.current_nodes_tail() == (0, len(expected))
    assert [find_nodes(store, q) for q in queries] == answers
    upgrade_engine(store.engine)
    brute_force_checks(store, rng)


_CHILD = textwrap.dedent("""
    import sys
    import numpy as np
    from graph_store import open_store
    store = open_store(sys.argv[1])
    rng = np.random.default_rng(int(sys.argv[2]))
    with store.read() as conn:
        ids = [r[0] for r in conn.exec_driver_sql("SELECT node_id FROM graph_current_nodes ORDER BY node_id").all()]
    while True:
        with store.graph_revision("pose_revision", "crash") as g:
            g.prefetch(ids)
            for node in ids:
                g.retransform_node(node, position=tuple(rng.uniform(0, 500, 3)))
            for _ in range(200):
                ids.append(g.create_node("static", "tree", position=tuple(rng.uniform(0, 500, 3)), label="tree"))
        print(g.revision, flush=True)
""")


@pytest.mark.slow
def test_process_killed_mid_transaction_leaves_no_partial_state(store_url):
    """SIGKILL of the writing process (its connection dropped mid-transaction, on PostgreSQL; an uncommitted
    WAL tail on DuckDB): the committed revisions are whole and the current table still equals the versions."""
    with open_store(store_url) as store:
        with store.graph_revision("observation", "seed") as g:
            for i in range(2000):
                g.create_node("static", "tree", position=(i % 50 * 10.0, i // 50 * 10.0, 0.0), label="tree")
    rng = np.random.default_rng(3)
    for attempt in range(3):
        child = subprocess.Popen([sys.executable, "-c", _CHILD, store_url, str(attempt)], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env={**os.environ})
        committed = [int(child.stdout.readline()) for _ in range(2)]  # two whole revisions, then kill in the next
        time.sleep(float(rng.uniform(0.02, 0.3)))
        child.send_signal(signal.SIGKILL)
        child.wait(30)
        with open_store(store_url) as store:
            assert store.current_graph_revision() >= committed[-1]
            assert current_table(store) == current_from_versions(store)
            with store.read() as conn:
                # every committed revision is whole: each of its created nodes has its version and its event
                orphans = conn.exec_driver_sql(
                    "SELECT count(*) FROM graph_nodes n WHERE NOT EXISTS "
                    "(SELECT 1 FROM graph_node_versions v WHERE v.node_id = n.node_id)").scalar()
                open_revisions = conn.exec_driver_sql(
                    "SELECT count(*) FROM graph_revisions r WHERE NOT EXISTS "
                    "(SELECT 1 FROM graph_events e WHERE e.revision = r.revision)").scalar()
            assert orphans == 0 and open_revisions == 0
            brute_force_checks(store, rng)


def test_the_idle_ingest_writer_compacts_the_current_table(duckdb_url):
    """The server's idle hook (ingest/writer.py) re-clusters a grown tail by itself, and answers stay the same."""
    from graph_store.migrate import upgrade_to_head
    from ingest.writer import IngestWriter

    upgrade_to_head(duckdb_url)
    rng = np.random.default_rng(8)
    with open_store(duckdb_url) as store:
        scatter_trees(store, rng, 2500, 500.0)
        before = find_nodes(store, NodeQuery(near=(250, 250), radius=60))
        assert store.current_nodes_tail() == (2500, 2500)
        writer = IngestWriter(store).start()
        try:
            deadline = time.monotonic() + 30
            while store.current_nodes_tail()[0] and time.monotonic() < deadline:
                time.sleep(0.2)
        finally:
            writer.stop()
        assert store.current_nodes_tail() == (0, 2500)
        assert find_nodes(store, NodeQuery(near=(250, 250), radius=60)) == before


def test_a_current_search_reads_its_revision_in_the_same_statement_with_or_without_matches(store):
    """The graph revision of a current answer comes from the search's own statement even when no node matches
    (one snapshot: no second read that could see a later revision than the rows)."""
    from graph_store import queries as store_queries

    def search(**filters):
        with store.read() as conn:
            return store_queries.search_nodes(conn, store_queries.NodeSearch(**filters))

    assert search(center=(0.0, 0.0), k=3) == store_queries.SearchResult(0, [])  # nothing written yet
    with store.graph_revision("observation", "two trees") as g:
        a = g.create_node("static", "tree", position=(10.0, 0.0, 0.0), label="tree")
        b = g.create_node("static", "tree", position=(0.0, 20.0, 0.0), label="tree")
    newest = store.current_graph_revision()
    for filters in ({"center": (500.0, 500.0), "radius": 5.0}, {"box": (100.0, 100.0, 200.0, 200.0)},
                    {"center": (0.0, 0.0), "radius": 50.0, "labels": ()}, {"layer": "road"},
                    {"center": (0.0, 0.0), "k": 5, "label": "car"}):
        assert search(**filters) == store_queries.SearchResult(newest, []), filters
    found = search(center=(0.0, 0.0), radius=50.0)
    assert found.revision == newest and [(r.node.node_id, r.distance) for r in found.rows] == [(a, 10.0), (b, 20.0)]
    nearest = search(center=(0.0, 0.0), k=1)
    assert nearest.revision == newest and [r.node.node_id for r in nearest.rows] == [a]


def test_a_driver_error_of_the_search_is_sqlalchemys_wrapped_error(store):
    """The search runs on the driver's cursor; its errors still reach callers as from exec_driver_sql."""
    import sqlalchemy as sa

    from graph_store import queries as store_queries

    with store.read() as conn:
        with pytest.raises(sa.exc.DBAPIError) as raised:
            store_queries._execute(conn, "SELECT no_such_column FROM graph_current_nodes v WHERE v.x > :x", {"x": 1.0})
        assert raised.value.orig is not None and not raised.value.connection_invalidated
        assert "no_such_column" in raised.value.statement
    assert find_nodes(store, NodeQuery(near=(0.0, 0.0), radius=5.0)).matches == ()  # the store still answers
