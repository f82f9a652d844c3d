"""Sustained ingest: 3 agent processes stream 20k-point keyframes over gRPC into each backend.

Prints acknowledged-durable keyframes/s and MB/s, and send-to-ack latency p50/p99, for the
streaming path and the unary fallback, on DuckDB and PostgreSQL, with the ratios between them.

Floors measured in the same run (``--floors``, default on), each with the same payload (the same keyframes, 3
writers): the store's raw bulk insert of the keyframe rows (``bulk_insert``: Arrow into DuckDB, binary COPY into
PostgreSQL, one transaction per ``--floor-batch`` rows, no checks; median of ``--floor-repeats``), the store's own ingest path
(``Store.write_ingest``: idempotency checks, commit order) in one process, and gRPC's own loopback throughput for
messages of the keyframe's size (a bytes echo server in another process, no protobuf, no store). The streaming
path's rate as a fraction of each floor is the figure to watch.

    .venv/bin/python -m bench.ingest [--keyframes 300] [--points 20000] [--backends duckdb,postgresql]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
import uuid

import numpy as np

from graph_store.migrate import upgrade_to_head
from urbansg.procs import free_port, wait_healthy

AGENTS = ("a1", "a2", "a3")
PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"


def agent_process(address: str, agent: str, token: str, n: int, n_points: int, mode: str, start_at: float, results,
                  rate: float = 0.0):
    import grpc

    from ingest.client import AgentClient, channel_for, keyframe_request
    from urbansg.v1 import ingest_pb2_grpc

    rng = np.random.default_rng(abs(hash(agent)) % 2**32)
    scans = [rng.normal(0, 20, (n_points, 4)).astype(np.float32) for _ in range(8)]
    T = np.eye(4)
    now = time.time()
    with AgentClient(address, agent, token, send_queue_size=512, max_in_flight=256) as client:
        client.register("bench")
        while time.time() < start_at:
            time.sleep(0.001)
        t0 = time.monotonic()
        latencies = []
        if mode == "stream":
            for seq in range(n):
                if rate:  # paced like a vehicle instead of as fast as possible
                    time.sleep(max(0.0, t0 + seq / rate - time.monotonic()))
                client.send_keyframe(seq, now + seq * 0.1, T, scans[seq % len(scans)])
            client.flush(600)
            latencies = client.stats.ack_latencies_s
            ok = client.stats.acked
        else:
            stub = ingest_pb2_grpc.IngestServiceStub(channel_for(address, token))
            ok = 0
            for seq in range(n):
                request = keyframe_request(agent, seq, now + seq * 0.1, T, scans[seq % len(scans)])
                sent = time.monotonic()
                try:
                    stub.Submit(request, timeout=30)
                    ok += 1
                except grpc.RpcError:
                    pass
                latencies.append(time.monotonic() - sent)
        results.put((agent, ok, time.monotonic() - t0, latencies))


def _gather(ctx, target, args_list: list[tuple], results, timeout_s: float) -> list:
    """One process per argument tuple; the result each puts on ``results``."""
    procs = [ctx.Process(target=target, args=args) for args in args_list]
    for p in procs:
        p.start()
    rows = [results.get(timeout=timeout_s) for _ in procs]
    for p in procs:
        p.join(30)
    return rows


def run_case(db_url: str, mode: str, n: int, n_points: int, rate: float = 0.0) -> dict:
    upgrade_to_head(db_url)
    tokens = {a: secrets.token_hex(8) for a in AGENTS}
    port = free_port()
    env = {**os.environ, "URBANSG_TOKENS": ",".join(f"{a}={t}" for a, t in tokens.items())}
    server = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", db_url, "--listen",
                               f"127.0.0.1:{port}", "--no-slam", "--no-scenegraph"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_healthy(f"127.0.0.1:{port}", server)
        ctx = mp.get_context("spawn")
        results = ctx.Queue()
        start_at = time.time() + 3.0  # after every agent has generated its scans and registered
        rows = _gather(ctx, agent_process, [(f"127.0.0.1:{port}", a, tokens[a], n, n_points, mode, start_at, results,
                                             rate) for a in AGENTS], results, 900)
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(60)
    acked = sum(r[1] for r in rows)
    wall = max(r[2] for r in rows)
    latencies = np.concatenate([r[3] for r in rows]) * 1000
    mb = acked * n_points * 16 / 1e6
    return {"backend": db_url.split(":")[0].split("+")[0], "mode": mode + (f"@{rate * len(AGENTS):g}/s" if rate else ""), "acked": acked, "expected": n * len(AGENTS),
            "keyframes_per_s": acked / wall, "mb_per_s": mb / wall,
            "latency_p50_ms": float(np.percentile(latencies, 50)), "latency_p99_ms": float(np.percentile(latencies, 99))}


def _floor_records(agent: str, n: int, n_points: int) -> list:
    """The benchmark agents' keyframes as the validator builds them (same scans, same hashing)."""
    import hashlib
    import struct

    from urbansg.core.records import KeyframeRecord

    rng = np.random.default_rng(abs(hash(agent)) % 2**32)
    scans = [rng.normal(0, 20, (n_points, 4)).astype("<f4").tobytes() for _ in range(8)]
    T, now, out = np.eye(4), time.time(), []
    for seq in range(n):
        scan = scans[seq % len(scans)]
        digest = hashlib.sha256(agent.encode() + struct.pack("<Qd", seq, now + seq * 0.1) + T.tobytes() + scan)
        out.append(KeyframeRecord(agent, seq, now + seq * 0.1, T, n_points, scan, None, digest.hexdigest()))
    return out


def store_floor(db_url: str, path: str, n: int, n_points: int, batch: int) -> dict:
    """keyframes/s of one store path into a fresh database, one process; the writers' rows interleaved in
    batches like the ingest writer's group commits. ``path``: raw_bulk_insert | store_write_ingest."""
    from graph_store import open_store
    from graph_store.bulk import bulk_insert
    from graph_store.store import keyframe_columns

    upgrade_to_head(db_url)
    records = [r for k in range(n) for r in (_floor_records(a, n, n_points)[k] for a in AGENTS)]
    with open_store(db_url) as store:
        for a in AGENTS:
            store.register_agent(a, "bench floor")
        t0 = time.perf_counter()
        for i in range(0, len(records), batch):
            chunk = records[i:i + batch]
            if path == "raw_bulk_insert":
                with store.write() as conn:
                    bulk_insert(conn, "keyframes", keyframe_columns(chunk, time.time()))
            else:
                store.write_ingest(chunk)
        wall = time.perf_counter() - t0
    return {"keyframes_per_s": len(records) / wall, "mb_per_s": len(records) * n_points * 16 / 1e6 / wall}


def _echo_server(port: int, ready) -> None:
    from concurrent import futures

    import grpc

    def stream(requests, context):
        for _ in requests:
            yield b"ok"

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=8),
                         options=[("grpc.max_receive_message_length", 64 << 20)])
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(
        "floor.Echo", {"Stream": grpc.stream_stream_rpc_method_handler(stream)}),))
    server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    ready.set()
    server.wait_for_termination()


def _echo_client(port: int, n: int, size: int, start_at: float, results) -> None:
    import grpc

    payload = np.random.default_rng(0).bytes(size)
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=[("grpc.max_send_message_length", 64 << 20)])
    call = channel.stream_stream("/floor.Echo/Stream")
    while time.time() < start_at:
        time.sleep(0.001)
    t0 = time.monotonic()
    acked = sum(1 for _ in call(payload for _ in range(n)))
    results.put((acked, time.monotonic() - t0))


def grpc_floor(n: int, n_points: int) -> dict:
    """Loopback gRPC streaming of ``n`` messages of a keyframe's size from each of 3 client processes."""
    ctx = mp.get_context("spawn")
    port, ready, results = free_port(), ctx.Event(), ctx.Queue()
    server = ctx.Process(target=_echo_server, args=(port, ready), daemon=True)
    server.start()
    try:
        ready.wait(30)
        start_at = time.time() + 2.0
        rows = _gather(ctx, _echo_client, [(port, n, n_points * 16 + 120, start_at, results)] * len(AGENTS), results, 600)
    finally:
        server.kill()
    acked, wall = sum(r[0] for r in rows), max(r[1] for r in rows)
    return {"messages_per_s": acked / wall, "mb_per_s": acked * n_points * 16 / 1e6 / wall}


def _fresh_database(backend: str, name: str) -> tuple[str, callable]:
    if backend == "duckdb":
        tmp = tempfile.mkdtemp(prefix="urbansg-bench-")
        return f"duckdb:///{tmp}/{name}.duckdb", (lambda: None)
    return postgres_url()


def postgres_url() -> tuple[str, callable]:
    import psycopg

    name = f"urbansg_bench_{uuid.uuid4().hex[:8]}"
    admin = psycopg.connect(PG_ADMIN, autocommit=True)
    admin.execute(f'CREATE DATABASE "{name}"')

    def drop():
        admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.close()

    return PG_ADMIN.rsplit("/", 1)[0] + f"/{name}", drop


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keyframes", type=int, default=300, help="keyframes per agent")
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--backends", default="duckdb,postgresql")
    parser.add_argument("--modes", default="stream,unary")
    parser.add_argument("--paced", type=float, default=15.0,
                        help="also stream at this total rate (the field load) to measure latency unloaded; 0: skip")
    parser.add_argument("--floors", action=argparse.BooleanOptionalAction, default=True,
                        help="also measure the floors: raw bulk insert, Store.write_ingest, gRPC loopback")
    parser.add_argument("--floor-batch", type=int, default=64,
                        help="rows per transaction of the store floors (the ingest writer's write_batch_max)")
    parser.add_argument("--floor-repeats", type=int, default=3, help="runs of each store floor (median kept)")
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args(argv)
    results = []
    cases = [(m, 0.0, args.keyframes) for m in args.modes.split(",")]
    if args.paced:
        cases.append(("stream", args.paced / len(AGENTS), max(30, int(args.paced * 4 / len(AGENTS)))))
    for backend in args.backends.split(","):
        for mode, rate, n in cases:
            url, cleanup = _fresh_database(backend, "bench")
            try:
                result = run_case(url, mode, n, args.points, rate)
            finally:
                cleanup()
            results.append(result)
            print(f"{backend:10s} {result['mode']:10s} {result['keyframes_per_s']:7.1f} keyframes/s {result['mb_per_s']:7.1f} MB/s  "
                  f"ack latency p50 {result['latency_p50_ms']:6.1f} ms p99 {result['latency_p99_ms']:6.1f} ms  "
                  f"({result['acked']}/{result['expected']} acked)", flush=True)
    by = {(r["backend"], r["mode"]): r["keyframes_per_s"] for r in results}
    for backend in args.backends.split(","):
        if (backend, "stream") in by and (backend, "unary") in by:
            print(f"{backend}: streaming / unary = {by[(backend, 'stream')] / by[(backend, 'unary')]:.2f}x")
    if args.floors:
        results.extend(_floors(args, by))
    if ("duckdb", "stream") in by and ("postgresql", "stream") in by:
        print(f"streaming: DuckDB / PostgreSQL = {by[('duckdb', 'stream')] / by[('postgresql', 'stream')]:.2f}x")
    print(f"target: >= 200 keyframes/s into DuckDB (field load 15/s); "
          f"measured {by.get(('duckdb', 'stream'), float('nan')):.0f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return results


def _floors(args, by: dict) -> list[dict]:
    out = []
    loop = grpc_floor(args.keyframes, args.points)
    out.append({"floor": "grpc_loopback", **loop})
    print(f"floor: gRPC loopback, {args.points * 16 / 1e3:.0f} kB messages: {loop['messages_per_s']:.0f} messages/s "
          f"{loop['mb_per_s']:.0f} MB/s", flush=True)
    for backend in args.backends.split(","):
        runs: dict[str, list] = {"raw_bulk_insert": [], "store_write_ingest": []}
        for _ in range(args.floor_repeats):  # interleaved: a load change on the shared machine hits both
            for path, rows in runs.items():
                url, cleanup = _fresh_database(backend, "floor")
                try:
                    rows.append(store_floor(url, path, args.keyframes, args.points, args.floor_batch))
                finally:
                    cleanup()
        floors = {path: sorted(rows, key=lambda r: r["keyframes_per_s"])[len(rows) // 2] for path, rows in runs.items()}
        stream = by.get((backend, "stream"), float("nan"))
        raw, own = floors["raw_bulk_insert"]["keyframes_per_s"], floors["store_write_ingest"]["keyframes_per_s"]
        out.append({"floor": "store", "backend": backend, **floors,
                    "stream_fraction_of_raw": stream / raw, "stream_fraction_of_store": stream / own,
                    "stream_fraction_of_grpc": stream / loop["messages_per_s"]})
        print(f"floor: {backend:10s} raw bulk insert {raw:7.1f} keyframes/s "
              f"({floors['raw_bulk_insert']['mb_per_s']:.0f} MB/s), Store.write_ingest {own:7.1f}/s; streaming over "
              f"gRPC reaches {100 * stream / raw:.0f} % of the raw insert (target >= 50 %), {100 * stream / own:.0f} % "
              f"of the store's path, {100 * stream / loop['messages_per_s']:.0f} % of gRPC loopback", flush=True)
    return out


if __name__ == "__main__":
    main()
