"""Sustained ingest: 3 agent processes stream 20k-point keyframes over gRPC into each backend.

Prints acknowledged-durable keyframes/s and MB/s, and send-to-ack latency p50/p99, for the
streaming path and the unary fallback, on DuckDB and PostgreSQL, with the ratios between them.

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
        procs = [ctx.Process(target=agent_process, args=(f"127.0.0.1:{port}", a, tokens[a], n, n_points, mode,
                                                           start_at, results, rate)) for a in AGENTS]
        for p in procs:
            p.start()
        rows = [results.get(timeout=900) for _ in procs]
        for p in procs:
            p.join(30)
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
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args(argv)
    results = []
    cases = [(m, 0.0, args.keyframes) for m in args.modes.split(",")]
    if args.paced:
        cases.append(("stream", args.paced / len(AGENTS), max(30, int(args.paced * 4 / len(AGENTS)))))
    for backend in args.backends.split(","):
        for mode, rate, n in cases:
            if backend == "duckdb":
                tmp = tempfile.mkdtemp(prefix="urbansg-bench-")
                url, cleanup = f"duckdb:///{tmp}/bench.duckdb", (lambda: None)
            else:
                url, cleanup = postgres_url()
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
    if ("duckdb", "stream") in by and ("postgresql", "stream") in by:
        print(f"streaming: DuckDB / PostgreSQL = {by[('duckdb', 'stream')] / by[('postgresql', 'stream')]:.2f}x")
    print(f"target: >= 200 keyframes/s into DuckDB (field load 15/s); "
          f"measured {by.get(('duckdb', 'stream'), float('nan')):.0f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return results


if __name__ == "__main__":
    main()
