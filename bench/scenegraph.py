"""Scene-graph builder: time to bring the graph up to date after a loop closure, on each backend.

A street of K keyframes 2 m apart; each keyframe sees 50 trees (1 m boxes, 5 cm noise), every tree is seen
from two consecutive keyframes, so the map holds 25 K objects from 50 K observations. A pose revision then
moves the last keyframes by 0.3 m (a loop-closure correction) so that 1k, 10k, ... observations move; the
builder's step() after it is timed, with the versions and events it wrote. A restarted builder (full
rebuild from the store, no writes) is timed as the alternative the incremental path avoids.

    .venv/bin/python -m bench.scenegraph [--observations 100000] [--backends duckdb,postgresql]
"""
from __future__ import annotations

import argparse
import hashlib
import tempfile
import time
import uuid

import numpy as np

from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from urbansg.core.records import (
    AgentTransformRecord, Box3, KeyframePoseRecord, KeyframeRecord, ObservationBatchRecord, StaticObservationRecord,
)
from scenegraph.builder import SceneGraphBuilder

PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"
PER_KEYFRAME = 50


def _pose(x: float, y: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:2, 3] = (x, y)
    return T


def fill(store, n_keyframes: int, rng: np.random.Generator) -> None:
    store.register_agent("a1")
    scan = np.zeros((4, 4), dtype="<f4").tobytes()
    items = []
    for k in range(n_keyframes):
        items.append(KeyframeRecord("a1", k, 1.7e9 + k, np.eye(4), 4, scan, None,
                                    hashlib.sha256(f"a1/{k}".encode()).hexdigest()))
        statics = []
        for owner in (k, k - 1):  # the trees of this keyframe's column and of the previous one
            for j in range(PER_KEYFRAME // 2):
                world = np.array([2.0 * owner + 1.0, -25.0 + 2.0 * j, 2.0]) + rng.normal(0, 0.05, 3)
                c = tuple(float(v) for v in world - (2.0 * k, 0.0, 0.0))
                statics.append(StaticObservationRecord("tree", 0.9, c, Box3(c, (1.0, 1.0, 4.0)), 0, None, "cam0"))
        items.append(ObservationBatchRecord("a1", k, 0, tuple(statics), (), hashlib.sha256(f"b{k}".encode()).hexdigest()))
        if len(items) >= 400:
            store.write_ingest(items)
            items = []
    store.write_ingest(items)
    publish(store, {k: _pose(2.0 * k) for k in range(n_keyframes)})


def publish(store, poses: dict[int, np.ndarray]) -> int:
    return store.write_pose_revision("loop_closure", [AgentTransformRecord("a1", "m", np.eye(4))],
                                     [KeyframePoseRecord("a1", k, T) for k, T in poses.items()])


def _written(store, revisions) -> tuple[int, int]:
    if not revisions:
        return 0, 0
    ids = ", ".join(str(r) for r in revisions)
    with store.read() as conn:
        versions = conn.exec_driver_sql(f"SELECT count(*) FROM graph_node_versions WHERE valid_from IN ({ids})").scalar()
        events = conn.exec_driver_sql(f"SELECT count(*) FROM graph_events WHERE revision IN ({ids})").scalar()
    return versions, events


def run_backend(url: str, n_obs: int, moves: list[int]) -> dict:
    upgrade_to_head(url)
    n_keyframes = n_obs // PER_KEYFRAME
    out = {}
    with open_store(url) as store:
        t0 = time.perf_counter()
        fill(store, n_keyframes, np.random.default_rng(0))
        out["fill_s"] = time.perf_counter() - t0
        builder = SceneGraphBuilder(store)
        t0 = time.perf_counter()
        first = builder.step()
        out["initial_s"] = time.perf_counter() - t0
        out["initial_written"] = _written(store, first.revisions)
        shift = 0.0
        for moved_obs in moves:
            shift += 0.3
            count = min(n_keyframes, max(1, moved_obs // PER_KEYFRAME))
            publish(store, {k: _pose(2.0 * k, shift) for k in range(n_keyframes - count, n_keyframes)})
            t0 = time.perf_counter()
            report = builder.step()
            elapsed = time.perf_counter() - t0
            versions, events = _written(store, report.revisions)
            out[moved_obs] = {"s": elapsed, "versions": versions, "events": events, "events_by_kind": report.events,
                              "rate": (versions + events) / elapsed, "timings": report.timings}
        t0 = time.perf_counter()
        again = SceneGraphBuilder(store)
        _ = again.state
        out["rebuild_s"] = time.perf_counter() - t0
        assert again.step().revisions == ()
    return out


def _pg_url() -> tuple[str, callable]:
    import psycopg

    admin = psycopg.connect(PG_ADMIN, autocommit=True)
    name = f"urbansg_bench_{uuid.uuid4().hex[:8]}"
    admin.execute(f'CREATE DATABASE "{name}"')

    def drop():
        admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.close()
    return f"{PG_ADMIN.rsplit('/', 1)[0]}/{name}", drop


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--observations", type=int, default=100_000, help="map size (observations)")
    parser.add_argument("--moves", default="1000,10000,100000", help="observations moved by each closure")
    parser.add_argument("--backends", default="duckdb,postgresql")
    args = parser.parse_args(argv)
    moves = [min(int(m), args.observations) for m in args.moves.split(",")]
    results = {}
    for backend in args.backends.split(","):
        if backend == "duckdb":
            with tempfile.TemporaryDirectory() as tmp:
                results[backend] = run_backend(f"duckdb:///{tmp}/bench.duckdb", args.observations, moves)
        else:
            url, drop = _pg_url()
            try:
                results[backend] = run_backend(url, args.observations, moves)
            finally:
                drop()
        r = results[backend]
        print(f"\n{backend}: map of {args.observations} observations; fill {r['fill_s']:.1f} s, "
              f"initial build {r['initial_s']:.1f} s (versions, events {r['initial_written']}), "
              f"full rebuild on restart {r['rebuild_s']:.1f} s")
        for m in moves:
            x = r[m]
            phases = ", ".join(f"{k} {v:.2f}" for k, v in sorted(x["timings"].items()))
            print(f"  closure moving {m:>6} obs: {x['s']:7.2f} s  versions {x['versions']:>6} events {x['events']:>6} "
                  f"{x['events_by_kind']}  {x['rate']:8.0f} rows/s  [{phases}]")
        small = r[moves[0]]["s"]
        print(f"  full rebuild / incremental ({moves[0]} moved): {r['rebuild_s'] / small:.1f}x")
    if len(results) == 2:
        a, b = results["duckdb"], results["postgresql"]
        for m in moves:
            print(f"DuckDB / PostgreSQL time, {m} moved: {a[m]['s'] / b[m]['s']:.2f}")
    for r in results.values():
        r["ratio_rebuild_vs_incremental"] = r["rebuild_s"] / r[moves[0]]["s"]
    return results


if __name__ == "__main__":
    main()
