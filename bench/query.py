"""Query latency over 1M object versions on each backend: radius, radius + text, as-of radius, node history.

A 5 km x 5 km city of 250k static objects (20 labels), each re-versioned in 4 passes (1M versions, 1000 graph
revisions, one event per version), written with the store's bulk paths (Arrow on DuckDB, COPY on PostgreSQL)
in the order the builder writes them: pass by pass, each pass in street order (vehicles map as they drive).
Passes 1-3 are bulk-loaded into the tables (then ``Store.rebuild_current_nodes``); the last pass goes through the
store's revision writer (which maintains ``graph_current_nodes``), then ``Store.compact_current_nodes`` re-clusters
it, as the ingest writer does when idle; the radius query is timed before and after that compaction.
Each query runs at random centres; p50/p99 of the library call api.queries.find_nodes / node_history.
The alternative measured in the same run is the naive plan a user would write on the views:
``SELECT ... FROM objects[_history] WHERE ST_Distance(geom, ST_Point(x, y)) <= 50`` (geometry built per row,
no index, no zone-map pruning). The floor measured in the same run is the same radius (and as-of radius) query
issued directly as one index probe on the driver's own connection, no SQLAlchemy and no query layer (PostgreSQL:
``&&`` on the GiST-indexed point, then the exact distance; DuckDB: the box on the Hilbert-clustered table, pruned by
its zone maps, then the exact distance), selecting the same columns (as of a revision: every version column and
the node's layer and kind, joined in), and the 10 nearest nodes ordered by distance
(``<->`` on the GiST index; DuckDB: a top-k over the table); ``*_vs_probe`` is the query layer's p50 over the
probe's (target <= 2x), each query layer call alternating with its probe's so that both see the same load.

    .venv/bin/python -m bench.query [--versions 1000000] [--queries 200] [--backends duckdb,postgresql]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
import uuid

import numpy as np

from api.queries import NodeQuery, find_nodes, node_history
from graph_store import open_store
from graph_store.bulk import bulk_insert
from graph_store.migrate import upgrade_to_head

PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"
CITY_M = 5000.0
PASSES = 4
REVISIONS_PER_PASS = 250
LABELS = ("traffic light", "traffic sign", "tree", "pole", "car", "bicycle", "building", "fence", "bench",
          "bus stop", "hydrant", "trash can", "street lamp", "bollard", "parking meter", "mailbox", "planter",
          "billboard", "crosswalk sign", "kiosk")


def _morton(ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
    key = np.zeros_like(ix)
    for bit in range(16):
        key |= ((ix >> bit) & 1) << (2 * bit) | ((iy >> bit) & 1) << (2 * bit + 1)
    return key


def city(n_versions: int, shuffle: bool, seed: int = 0) -> dict:
    """Column arrays for graph_revisions / graph_nodes / graph_node_versions / events."""
    rng = np.random.default_rng(seed)
    n_nodes = n_versions // PASSES
    # mapping order: the fleet sweeps the city block by block (Z-order of 100 m blocks), so consecutive
    # nodes are near each other, as when vehicles map the streets they drive
    x, y = rng.uniform(0, CITY_M, n_nodes), rng.uniform(0, CITY_M, n_nodes)
    order = np.argsort(_morton((x // 100).astype(np.int64), (y // 100).astype(np.int64)), kind="stable")
    x, y = x[order], y[order]
    node_id = np.arange(1, n_nodes + 1)
    label_idx = rng.integers(0, len(LABELS), n_nodes)
    n_rev = PASSES * REVISIONS_PER_PASS
    rev_in_pass = (np.arange(n_nodes) * REVISIONS_PER_PASS) // n_nodes + 1
    valid_from = np.concatenate([rev_in_pass + p * REVISIONS_PER_PASS for p in range(PASSES)])
    valid_to = np.concatenate([rev_in_pass + (p + 1) * REVISIONS_PER_PASS for p in range(PASSES - 1)] +
                              [np.zeros(n_nodes, np.int64)])
    jitter = rng.normal(0, 0.1, (2, PASSES * n_nodes))
    versions = {
        "node_id": np.tile(node_id, PASSES), "version": np.repeat(np.arange(1, PASSES + 1), n_nodes),
        "valid_from": valid_from, "valid_to": valid_to,
        "label": np.tile(np.array(LABELS, dtype=object)[label_idx], PASSES),
        "x": np.tile(x, PASSES) + jitter[0], "y": np.tile(y, PASSES) + jitter[1], "z": np.full(PASSES * n_nodes, 1.0),
    }
    if shuffle:
        perm = rng.permutation(PASSES * n_nodes)
        versions = {k: v[perm] for k, v in versions.items()}
    return {"n_nodes": n_nodes, "n_revisions": n_rev, "labels": label_idx, "versions": versions}


def load(store, data: dict) -> dict:
    """Passes 1..3 bulk-loaded into the tables (the history), then ``Store.rebuild_current_nodes``; the last pass
    (250 revisions of 1,000 retransforms) through the store's revision writer, which keeps graph_current_nodes
    exact as it goes; then ``Store.compact_current_nodes`` (what the ingest writer runs when idle). Returns the
    seconds of each step."""
    t0 = time.perf_counter()
    v = data["versions"]
    n_nodes = data["n_nodes"]
    history = v["version"] < PASSES  # passes 1..3; the last of them is current until pass 4 is written
    h = {k: a[history] for k, a in v.items()}
    n = int(history.sum())
    history_revisions = (PASSES - 1) * REVISIONS_PER_PASS
    now = time.time()
    with store.write() as conn:
        revs = np.arange(1, history_revisions + 1)
        bulk_insert(conn, "graph_revisions", {"revision": revs.tolist(), "created_at": (now - 1e4 + revs).tolist(),
                                              "cause_kind": ["pose_revision"] * len(revs),
                                              "cause_ref": [""] * len(revs), "pose_revision": [None] * len(revs)})
        bulk_insert(conn, "graph_nodes", {"node_id": np.arange(1, n_nodes + 1).tolist(), "layer": ["static"] * n_nodes,
                                          "kind": np.array(LABELS, dtype=object)[data["labels"]].tolist(),
                                          "created_revision": (np.arange(n_nodes) * REVISIONS_PER_PASS // n_nodes + 1).tolist()})
        valid_to = [None if t == 0 or f > history_revisions - REVISIONS_PER_PASS else int(t)
                    for f, t in zip(h["valid_from"], h["valid_to"])]
        bulk_insert(conn, "graph_node_versions", {
            "node_id": h["node_id"].tolist(), "version": h["version"].tolist(), "valid_from": h["valid_from"].tolist(),
            "valid_to": valid_to, "label": h["label"].tolist(), "x": h["x"].tolist(), "y": h["y"].tolist(),
            "z": h["z"].tolist(), "attributes": ["{}"] * n})
        # one event per version (create for version 1, retransform after), in revision order like the writer
        order = np.argsort(h["valid_from"], kind="stable")
        event_id = np.arange(1, n + 1)
        events = {"event_id": event_id.tolist(), "revision": h["valid_from"][order].tolist(),
                  "kind": np.where(h["version"][order] == 1, "create", "retransform").tolist(),
                  "cause_kind": ["pose_revision"] * n, "cause_ref": [""] * n, "created_at": [now] * n,
                  "details": ["{}"] * n}
        if store.dialect == "duckdb":
            from graph_store.backends import EVENT_ROW_HASH_SQL

            bulk_insert(conn, "graph_events", events, extra_sql={"row_hash": EVENT_ROW_HASH_SQL})
        else:
            bulk_insert(conn, "graph_events", events)
        bulk_insert(conn, "graph_event_nodes", {"event_id": event_id.tolist(), "node_id": h["node_id"][order].tolist(),
                                                "role": ["subject"] * n})
        # the sequences the revision writer draws from continue after the bulk-loaded ids
        for sequence, last in (("graph_revision_seq", history_revisions), ("graph_node_id_seq", n_nodes),
                               ("graph_event_id_seq", n)):
            if store.dialect == "duckdb":
                conn.exec_driver_sql(f"SELECT max(nextval('{sequence}')) FROM range({last})")
            else:
                conn.exec_driver_sql(f"SELECT setval('{sequence}', {last})")
    t_bulk = time.perf_counter()
    store.rebuild_current_nodes()
    t_rebuild = time.perf_counter()
    last = ~history
    node_id, valid_from, x, y = v["node_id"][last], v["valid_from"][last], v["x"][last], v["y"][last]
    for revision in range(history_revisions + 1, history_revisions + REVISIONS_PER_PASS + 1):
        pick = np.nonzero(valid_from == revision)[0]
        with store.graph_revision("pose_revision", f"bench pass {PASSES}") as g:
            g.prefetch(node_id[pick].tolist())
            for i in pick:
                g.retransform_node(int(node_id[i]), position=(float(x[i]), float(y[i]), 1.0))
        assert g.revision == revision, (g.revision, revision)
    t_writer = time.perf_counter()
    if store.dialect == "postgresql":
        with store.write() as conn:
            conn.exec_driver_sql("ANALYZE")
    tail = store.current_nodes_tail()
    times = {"bulk_s": t_bulk - t0, "rebuild_current_s": t_rebuild - t_bulk, "writer_pass_s": t_writer - t_rebuild,
             "tail_rows_before_compaction": tail[0]}
    return times


def compact(store) -> dict:
    t0 = time.perf_counter()
    rows = store.compact_current_nodes()
    return {"compact_s": time.perf_counter() - t0, "compacted_rows": rows}


def percentiles(times: list[float], cpu: list[float]) -> dict:
    ms, cpu_ms = np.array(times) * 1e3, np.array(cpu) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "cpu_p50_ms": float(np.percentile(cpu_ms, 50)), "cpu_p99_ms": float(np.percentile(cpu_ms, 99))}


def timed(fn, args_list) -> dict:
    """Wall-clock latency, and the CPU time this process spent on it (all its threads: on DuckDB that is the
    whole query; on PostgreSQL only the client's share). On a shared, overloaded machine the wall clock
    mostly measures waiting for a core; the CPU time is what the query costs."""
    for args in args_list[:5]:  # warm caches and the text model
        fn(*args)
    times, cpu = [], []
    for args in args_list:
        t0, c0 = time.perf_counter(), time.process_time()
        fn(*args)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return percentiles(times, cpu)


def timed_pair(fn_a, fn_b, args_list) -> tuple[dict, dict]:
    """``timed`` for two functions alternating call by call on the same arguments (a, b, a, b, ...), so a change of
    the machine's load during the measurement reaches both alike and their ratio holds on a shared machine."""
    for args in args_list[:5]:
        fn_a(*args)
        fn_b(*args)
    samples = {fn: ([], []) for fn in (fn_a, fn_b)}
    for args in args_list:
        for fn in (fn_a, fn_b):
            t0, c0 = time.perf_counter(), time.process_time()
            fn(*args)
            samples[fn][0].append(time.perf_counter() - t0)
            samples[fn][1].append(time.process_time() - c0)
    return percentiles(*samples[fn_a]), percentiles(*samples[fn_b])


def naive_radius(store, cx: float, cy: float, revision: int | None = None) -> list:
    view = "objects" if revision is None else "objects_history"
    as_of = "" if revision is None else f" AND valid_from <= {revision} AND (valid_to IS NULL OR valid_to > {revision})"
    with store.read() as conn:
        return conn.exec_driver_sql(
            f"SELECT object_id, label, x, y, ST_Distance(geom, ST_Point({cx}, {cy})) AS d FROM {view} "
            f"WHERE ST_Distance(geom, ST_Point({cx}, {cy})) <= 50{as_of} ORDER BY d").all()


def direct_probe(store, raw, cx: float, cy: float, revision: int | None = None, radius: float = 50.0) -> list:
    """The radius query as one index probe on the driver connection ``raw`` (see the module docstring)."""
    from graph_store.current_nodes import COLUMNS

    cx, cy = float(cx), float(cy)
    x0, y0, x1, y1 = cx - radius, cy - radius, cx + radius, cy + radius
    if store.dialect == "postgresql":
        box = f"ST_Point(v.x, v.y) && ST_MakeEnvelope({x0!r}, {y0!r}, {x1!r}, {y1!r})"
    else:
        box = f"v.x BETWEEN {x0!r} AND {x1!r} AND v.y BETWEEN {y0!r} AND {y1!r}"
    exact = f"(v.x - {cx!r}) * (v.x - {cx!r}) + (v.y - {cy!r}) * (v.y - {cy!r}) <= {radius * radius!r}"
    if revision is None:
        sql = f"SELECT {', '.join('v.' + c for c in COLUMNS)} FROM graph_current_nodes v WHERE {box} AND {exact}"
    else:
        # the answer the query layer gives: every version column, and each node's layer and kind (joined)
        columns = ", ".join(f"v.{c}" for c in COLUMNS if c not in ("layer", "kind"))
        sql = (f"SELECT {columns}, v.valid_to, n.layer, n.kind FROM graph_node_versions v "
               f"JOIN graph_nodes n ON n.node_id = v.node_id WHERE {box} AND {exact} AND v.valid_from <= {revision} "
               f"AND (v.valid_to IS NULL OR v.valid_to > {revision})")
    return _fetch(raw, sql)


def direct_nearest(store, raw, cx: float, cy: float, k: int = 10) -> list:
    """The k nearest current nodes as one statement on the driver connection ``raw`` (PostgreSQL: ``<->`` on the
    GiST-indexed point, an index-ordered scan; DuckDB: ordered by squared distance, a top-k over the table)."""
    from graph_store.current_nodes import COLUMNS

    cx, cy = float(cx), float(cy)
    order = (f"ST_Point(v.x, v.y) <-> ST_Point({cx!r}, {cy!r})" if store.dialect == "postgresql"
             else f"(v.x - {cx!r}) * (v.x - {cx!r}) + (v.y - {cy!r}) * (v.y - {cy!r})")
    return _fetch(raw, f"SELECT {', '.join('v.' + c for c in COLUMNS)} FROM graph_current_nodes v "
                       f"ORDER BY {order} LIMIT {int(k)}")  # no tie-break: the bare index walk


def _fetch(raw, sql: str) -> list:
    cursor = raw.cursor()  # on DuckDB duckdb_engine's thin wrapper over the duckdb cursor
    try:
        cursor.execute(sql)
        return cursor.fetchall()
    finally:
        cursor.close()


def measure(store, n_queries: int, n_nodes: int, alternative: bool = True) -> dict:
    rng = np.random.default_rng(1)
    centres = [tuple(rng.uniform(100, CITY_M - 100, 2)) for _ in range(n_queries)]
    mid = PASSES * REVISIONS_PER_PASS // 2 + 7
    count = len(find_nodes(store, NodeQuery(near=centres[0], radius=50)).matches)
    figures = {
        "results_per_radius_query": count,
        "radius_50m_text": timed(lambda c: find_nodes(store, NodeQuery(near=c, radius=50, text="traffic signal",
                                                                       min_score=0.6)), [(c,) for c in centres]),
        "node_history": timed(lambda n: node_history(store, n),
                              [(int(n),) for n in rng.integers(1, n_nodes + 1, n_queries)]),
    }
    raw = store.engine.raw_connection()
    try:
        # each query layer call and its probe alternate (timed_pair): the ratio is of the same moments' load
        for key, layer, probe in (
                ("radius_50m", lambda c: find_nodes(store, NodeQuery(near=c, radius=50)),
                 lambda c: direct_probe(store, raw, *c)),
                ("as_of_radius_50m", lambda c: find_nodes(store, NodeQuery(near=c, radius=50, revision=mid)),
                 lambda c: direct_probe(store, raw, *c, mid)),
                ("nearest_10", lambda c: find_nodes(store, NodeQuery(near=c, k=10)),
                 lambda c: direct_nearest(store, raw, *c))):
            figures[key], figures[f"probe_{key}"] = timed_pair(layer, probe, [(c,) for c in centres])
        got = [m.node.node_id for m in find_nodes(store, NodeQuery(near=centres[0], k=10)).matches]
        assert sorted(got) == sorted(r[0] for r in direct_nearest(store, raw, *centres[0])), "k nearest disagree"
        got = sorted(m.node.node_id for m in find_nodes(store, NodeQuery(near=centres[0], radius=50)).matches)
        assert got == sorted(r[0] for r in direct_probe(store, raw, *centres[0])), "query layer and probe disagree"
        got = sorted(m.node.node_id for m in find_nodes(store, NodeQuery(near=centres[0], radius=50, revision=mid)).matches)
        assert got == sorted(r[0] for r in direct_probe(store, raw, *centres[0], mid)), "as-of: layer and probe disagree"
    finally:
        raw.close()
    for key in ("radius_50m", "as_of_radius_50m", "nearest_10"):
        figures[f"{key}_vs_probe"] = figures[key]["p50_ms"] / figures[f"probe_{key}"]["p50_ms"]
        figures[f"{key}_cpu_vs_probe"] = figures[key]["cpu_p50_ms"] / max(figures[f"probe_{key}"]["cpu_p50_ms"], 1e-6)
    if alternative:
        few = [(c,) for c in centres[: max(10, n_queries // 10)]]
        figures["naive_view_radius_50m"] = timed(lambda c: naive_radius(store, *c), few)
        figures["naive_view_as_of_radius_50m"] = timed(lambda c: naive_radius(store, *c, mid), few)
        got = sorted(m.node.node_id for m in find_nodes(store, NodeQuery(near=centres[0], radius=50)).matches)
        assert got == sorted(r[0] for r in naive_radius(store, *centres[0])), "the two plans disagree"
        for key in ("radius_50m", "as_of_radius_50m"):
            naive = figures[f"naive_view_{key}"]["p50_ms"]
            figures[f"{key}_speedup_vs_naive"] = naive / figures[key]["p50_ms"]
    return figures


def run_backend(backend: str, n_versions: int, n_queries: int) -> dict:
    admin = name = None
    with tempfile.TemporaryDirectory() as tmp:
        if backend == "postgresql":
            import psycopg

            admin = psycopg.connect(PG_ADMIN, autocommit=True)
            name = f"urbansg_bq_{uuid.uuid4().hex[:8]}"
            admin.execute(f'CREATE DATABASE "{name}"')
            url = f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
        else:
            url = f"duckdb:///{tmp}/bench.duckdb"
        try:
            upgrade_to_head(url)
            data = city(n_versions, shuffle=False)
            with open_store(url) as store:
                result = {"backend": backend, "versions": n_versions, **load(store, data)}
                centres = [(tuple(c),) for c in np.random.default_rng(2).uniform(100, CITY_M - 100, (50, 2))]
                # the last pass as the writer left it: its rows appended in the order they were written
                result["radius_50m_before_compaction"] = timed(
                    lambda c: find_nodes(store, NodeQuery(near=c, radius=50)), centres)
                result.update(compact(store))
                result["load_s"] = sum(result[k] for k in ("bulk_s", "rebuild_current_s", "writer_pass_s", "compact_s"))
                result.update(measure(store, n_queries, data["n_nodes"]))
            return result
        finally:
            if admin is not None:
                admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
                admin.close()


def report(r: dict) -> str:
    lines = [f"{r['backend']}: {r['versions']:,} versions loaded in {r['load_s']:.1f} s (bulk {r['bulk_s']:.1f} s, "
             f"rebuild of graph_current_nodes {r['rebuild_current_s']:.1f} s, last pass through the revision writer "
             f"{r['writer_pass_s']:.1f} s, compaction of {r['compacted_rows']:,} rows {r['compact_s']:.1f} s); "
             f"{r['results_per_radius_query']} nodes in a 50 m radius"]
    for key in ("radius_50m", "radius_50m_text", "as_of_radius_50m", "nearest_10", "node_history", "probe_radius_50m",
                "probe_as_of_radius_50m", "probe_nearest_10", "naive_view_radius_50m",
                "naive_view_as_of_radius_50m", "radius_50m_before_compaction"):
        if key in r:
            lines.append(f"  {key:32s} p50 {r[key]['p50_ms']:8.2f} ms   p99 {r[key]['p99_ms']:8.2f} ms   "
                         f"(cpu p50 {r[key].get('cpu_p50_ms', float('nan')):7.2f} ms, "
                         f"p99 {r[key].get('cpu_p99_ms', float('nan')):7.2f} ms)")
    for key in ("radius_50m_speedup_vs_naive", "as_of_radius_50m_speedup_vs_naive"):
        if key in r:
            lines.append(f"  {key:32s} x{r[key]:.1f}")
    for key in ("radius_50m", "as_of_radius_50m", "nearest_10"):
        if f"{key}_vs_probe" in r:
            lines.append(f"  {key + ' vs direct probe':32s} wall x{r[key + '_vs_probe']:.2f}, "
                         f"cpu x{r[key + '_cpu_vs_probe']:.2f} (target <= 2x)")
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--versions", type=int, default=1_000_000)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--backends", default="duckdb,postgresql")
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args(argv)
    results = {}
    for backend in args.backends.split(","):
        results[backend] = run_backend(backend, args.versions, args.queries)
        print(report(results[backend]), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return results


if __name__ == "__main__":
    main()
