"""Load: many agent processes stream keyframes into one server process for a fixed time.

Prints, per backend, the send-to-ack latency p50/p95/p99 (AgentClient.stats.ack_latencies_s: from the moment a
message goes onto the stream until its ack, so after the client's own queue), acknowledged keyframes/s, the
server's RSS at start / max / end (VmRSS, sampled every second) and the machine's load average, and checks that
every acknowledged keyframe is stored. tests/service/test_fault_injection.py runs the same load as a test.

Unpaced (--rate 0), every agent keeps its client's whole in-flight window (128) full, so the latency is about
agents x 128 / throughput (Little's law): a measure of queueing, not of the server. Give --rate (e.g. 5, a vehicle's
keyframe rate) for the latency at a load the server keeps up with. Unpaced, the store grows by about 1 GB a minute
on this machine (2000 points); it is deleted afterwards.

    .venv/bin/python -m bench.load [--agents 12] [--seconds 600] [--db duckdb,postgresql] [--points 2000]
                                   [--rate 0] [--memory-limit 4GB]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.ingest import PG_ADMIN, postgres_url  # one way to make and drop a benchmark database
from graph_store.migrate import upgrade_to_head
from urbansg.procs import free_port, rss_bytes, wait_healthy


def agent_process(address: str, agent: str, token: str, seconds: float, n_points: int, rate: float, start_at: float,
                  results) -> None:
    from ingest.client import AgentClient

    rng = np.random.default_rng(abs(hash(agent)) % 2**32)
    scans = [rng.normal(0, 20, (n_points, 4)).astype(np.float32) for _ in range(8)]
    T = np.eye(4)
    with AgentClient(address, agent, token) as client:
        client.register("bench.load")
        while time.time() < start_at:
            time.sleep(0.001)
        t0 = time.monotonic()
        seq = 0
        while time.monotonic() - t0 < seconds:
            if rate:  # paced like a vehicle instead of as fast as the bounded queue takes them
                time.sleep(max(0.0, t0 + seq / rate - time.monotonic()))
            client.send_keyframe(seq, time.time(), T, scans[seq % len(scans)])
            seq += 1
        flushed = client.flush(600)
        elapsed = time.monotonic() - t0
        results.put({"agent": agent, "sent": seq, "acked": client.stats.acked, "rejected": len(client.stats.rejected),
                     "flushed": flushed, "elapsed_s": elapsed,
                     "latencies_s": np.asarray(client.stats.ack_latencies_s, dtype=np.float32)})


class RssSampler(threading.Thread):
    def __init__(self, pid: int, interval_s: float = 1.0):
        super().__init__(name="rss-sampler", daemon=True)
        self.pid, self.interval_s = pid, interval_s
        self.samples: list[int] = []
        self.done = threading.Event()

    def run(self) -> None:
        while True:
            if (rss := rss_bytes(self.pid)) is not None:
                self.samples.append(rss)
            if self.done.wait(self.interval_s):
                return


def store_size_bytes(db_url: str) -> int:
    if db_url.startswith("duckdb"):
        path = Path(db_url.split(":///", 1)[1])
        return sum(p.stat().st_size for p in path.parent.glob(path.name + "*") if p.is_file())
    import psycopg

    with psycopg.connect(PG_ADMIN, autocommit=True) as admin:
        return admin.execute("SELECT pg_database_size(%s)", (db_url.rsplit("/", 1)[1],)).fetchone()[0]


def run_case(db_url: str, agents: int, seconds: float, n_points: int, rate: float, memory_limit: str | None) -> dict:
    from graph_store import open_store

    upgrade_to_head(db_url)
    names = [f"a{i}" for i in range(1, agents + 1)]
    tokens = {a: secrets.token_hex(8) for a in names}
    port = free_port()
    env = {**os.environ, "URBANSG_TOKENS": ",".join(f"{a}={t}" for a, t in tokens.items())}
    if memory_limit:
        env["URBANSG_STORE__DUCKDB_MEMORY_LIMIT"] = memory_limit
    server = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", db_url, "--listen",
                               f"127.0.0.1:{port}", "--no-slam", "--no-scenegraph"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    load_start = os.getloadavg()
    try:
        wait_healthy(f"127.0.0.1:{port}", server, timeout_s=120)
        sampler = RssSampler(server.pid)
        sampler.start()
        ctx = mp.get_context("spawn")
        results = ctx.Queue()
        start_at = time.time() + 3.0 + 0.25 * agents  # after every agent has started, made its scans and registered
        procs = [ctx.Process(target=agent_process, args=(f"127.0.0.1:{port}", a, tokens[a], seconds, n_points, rate,
                                                           start_at, results)) for a in names]
        for p in procs:
            p.start()
        rows = [results.get(timeout=seconds + 900) for _ in procs]
        for p in procs:
            p.join(30)
        sampler.done.set()
        sampler.join(5)
        load_end = os.getloadavg()
    finally:
        server.send_signal(signal.SIGTERM)
        exit_code = server.wait(120)
    with open_store(db_url) as store:
        stored = sum(store.keyframe_counts().values())
    acked = sum(r["acked"] for r in rows)
    wall = max(r["elapsed_s"] for r in rows)
    latencies = np.concatenate([r["latencies_s"] for r in rows]).astype(np.float64) * 1000
    p50, p95, p99 = (float(v) for v in np.percentile(latencies, [50, 95, 99])) if len(latencies) else (np.nan,) * 3
    rss = sampler.samples
    return {"backend": db_url.split(":")[0].split("+")[0], "agents": agents, "seconds": seconds, "points": n_points,
            "rate_per_agent": rate, "duckdb_memory_limit": memory_limit or "server default",
            "sent": sum(r["sent"] for r in rows), "acked": acked, "stored": stored,
            "rejected": sum(r["rejected"] for r in rows), "all_flushed": all(r["flushed"] for r in rows),
            "keyframes_per_s": acked / wall, "mb_per_s": acked * n_points * 16 / 1e6 / wall,
            "latency_p50_ms": p50, "latency_p95_ms": p95, "latency_p99_ms": p99,
            "rss_start_mib": rss[0] / 2**20, "rss_max_mib": max(rss) / 2**20, "rss_end_mib": rss[-1] / 2**20,
            "store_mib": store_size_bytes(db_url) / 2**20, "server_exit": exit_code,
            "load_average_start": load_start, "load_average_end": load_end}


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=12, help="agent processes streaming at once")
    parser.add_argument("--seconds", type=float, default=600.0, help="how long each agent streams")
    parser.add_argument("--db", default="duckdb,postgresql", help="backends: duckdb, postgresql or both")
    parser.add_argument("--points", type=int, default=2000, help="points per keyframe scan (16 bytes each)")
    parser.add_argument("--rate", type=float, default=0.0, help="keyframes/s per agent; 0: as fast as acked")
    parser.add_argument("--memory-limit", help="URBANSG_STORE__DUCKDB_MEMORY_LIMIT of the server (default: its own)")
    args = parser.parse_args(argv)
    results = []
    for backend in args.db.split(","):
        if backend == "duckdb":
            tmp = tempfile.mkdtemp(prefix="urbansg-bench-load-")
            url, cleanup = f"duckdb:///{tmp}/load.duckdb", (lambda tmp=tmp: shutil.rmtree(tmp, ignore_errors=True))
        elif backend == "postgresql":
            url, cleanup = postgres_url()
        else:
            parser.error(f"unknown backend {backend!r}: duckdb or postgresql")
        try:
            r = run_case(url, args.agents, args.seconds, args.points, args.rate, args.memory_limit)
        finally:
            cleanup()
        results.append(r)
        ok = r["acked"] <= r["stored"] and r["all_flushed"] and r["server_exit"] == 0
        print(f"{r['backend']:10s} {r['agents']} agents x {r['seconds']:g} s, {r['points']} points: "
              f"{r['keyframes_per_s']:6.1f} keyframes/s {r['mb_per_s']:5.1f} MB/s  ack latency p50 "
              f"{r['latency_p50_ms']:6.0f} ms p95 {r['latency_p95_ms']:6.0f} ms p99 {r['latency_p99_ms']:6.0f} ms  "
              f"server RSS start {r['rss_start_mib']:.0f} MiB max {r['rss_max_mib']:.0f} MiB end {r['rss_end_mib']:.0f} MiB "
              f"(DuckDB limit: {r['duckdb_memory_limit']})  store {r['store_mib']:.0f} MiB  "
              f"load average {' '.join(f'{v:.2f}' for v in r['load_average_start'])} -> "
              f"{' '.join(f'{v:.2f}' for v in r['load_average_end'])}  "
              f"{r['acked']}/{r['sent']} acked, {r['stored']} stored, {r['rejected']} rejected"
              + ("" if ok else "  CHECK FAILED"), flush=True)
    return results


if __name__ == "__main__":
    main()
