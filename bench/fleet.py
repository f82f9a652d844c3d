"""Fleet benchmark (issue 16, item 6): recorded agents replayed through real servers over gRPC.

The messages of the showcase's three simulated agents (600 frames each, perception included) are recorded once
(``--recording``, made when missing: about two minutes); each run then replays N agents into a fresh PostgreSQL
database: agent k replays drive k mod 3 under its own id, in an odometry frame of its own (a random rigid offset: the
server is not told how the agents' frames relate) with its own point noise (1 cm), starting ``k * stagger`` seconds
after the first. At ``--rate real`` every message leaves when its keyframe's stamp comes due (10 Hz frames, about
one keyframe a second per agent); at ``max`` as fast as the servers take them. Copies of one drive cover the same
streets, so the SLAM worker sees far more inter-agent loop candidates than a fleet spread over a city would.

Configurations, in the same run: ``one`` (one `urbansg serve` with every role), ``r1`` / ``r2`` (1 or 2 ingest
replicas plus two worker servers, one leading each worker role: urbansg.topology). Printed per run: acknowledged
keyframes/s, send-to-ack p50/p99 (every message), keyframe-to-pose p50/p99 (a keyframe's storing to the first pose
revision that places it; the reference system re-optimises every 3 s, so its figure is up to 3 s plus the
optimisation), scene-graph lag p50/p99 (a pose revision to the first graph revision built on it), the servers' CPU
ms per keyframe (all their processes), the keyframes left unplaced when the run settled, and keyframe-to-pose per
quarter of the run (does it grow with the graph?). ``--laps L`` replays each agent's drive L times in a row as new
vehicles (new ids), to grow the graph.

    .venv/bin/python -m bench.fleet [--agents 3,10,30] [--configs one,r1,r2] [--rate real|max] [--laps 1]
                                    [--json bench/results/fleet.json]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import pickle
import secrets
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

RECORDING = Path("bench/results/fleet-recording.pkl")
REFERENCE_CADENCE_S = 3.0  # the reference system re-optimises its pose graph every 3 s (REFERENCE.md)


# -- recording --------------------------------------------------------------------------------------------------
class _Recorder:
    """Stands in for an AgentClient under agent.streaming.GrpcSink: keeps each request with its keyframe's stamp."""

    def __init__(self):
        self.messages: list[tuple[float, bytes]] = []
        self._stamp = 0.0

    def send_keyframe(self, seq, stamp, T_odom_keyframe, points, labels=None):
        from ingest.client import keyframe_request

        self._stamp = stamp
        self.messages.append((stamp, keyframe_request("rec", seq, stamp, T_odom_keyframe, points, labels)
                              .SerializeToString()))

    def send_observations(self, keyframe_seq, batch, static=(), dynamic=()):
        from urbansg.v1 import ingest_pb2

        request = ingest_pb2.IngestRequest(observations=ingest_pb2.ObservationBatch(
            agent_id="rec", keyframe_seq=keyframe_seq, batch=batch, static_objects=list(static),
            dynamic_objects=list(dynamic)))
        self.messages.append((self._stamp, request.SerializeToString()))


def _record_agent(spec: str, index: int) -> list[tuple[float, bytes]]:
    """(seconds after the first keyframe, request) of one agent; the requests keep the simulator's stamps."""
    from agent.runner import default_detector_kind, make_detector, run
    from agent.streaming import GrpcSink
    from urbansg.core.agent_config import AgentConfig
    from urbansg.sources.spec import open_dataset

    config = AgentConfig()
    recorder = _Recorder()
    run(open_dataset(spec, agent=index), config, make_detector(default_detector_kind(spec)),
        GrpcSink(recorder, 0.0, config.projection.max_object_points))
    t0 = recorder.messages[0][0]
    return [(t - t0, raw) for t, raw in recorder.messages], t0


def record(path: Path) -> dict:
    from urbansg.demo import DemoConfig

    spec = DemoConfig().spec()
    print(f"recording the showcase's 3 agents once ({spec}) ...", flush=True)
    started = time.monotonic()
    with mp.get_context("spawn").Pool(2) as pool:
        recorded = pool.starmap(_record_agent, [(spec, i) for i in range(3)])
    recording = {"spec": spec, "drives": [d for d, _ in recorded], "first_stamps": [t0 for _, t0 in recorded]}
    drives = recording["drives"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(recording))
    print(f"recorded {sum(len(d) for d in drives)} messages in {time.monotonic() - started:.0f} s -> {path}")
    return recording


# -- replay -----------------------------------------------------------------------------------------------------
def _variant(drive, agent_id: str, rng: np.random.Generator, stamp_offset_s: float):
    """The drive as another vehicle: its own id, odometry frame (a random offset) and point noise; stamps moved by
    ``stamp_offset_s`` (the server accepts stamps near its clock only)."""
    from ingest.wire import matrix_of, transform_message
    from urbansg.v1 import ingest_pb2

    yaw = rng.uniform(-np.pi, np.pi)
    T_offset = np.eye(4)
    T_offset[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T_offset[:2, 3] = rng.uniform(-500, 500, 2)
    out = []
    for t, raw in drive:
        request = ingest_pb2.IngestRequest.FromString(raw)
        if request.HasField("keyframe"):
            kf = request.keyframe
            kf.agent_id = agent_id
            kf.stamp += stamp_offset_s
            kf.T_odom_keyframe.CopyFrom(transform_message(T_offset @ matrix_of(kf.T_odom_keyframe)))
            xyzi = np.frombuffer(kf.scan.xyzi, "<f4").reshape(-1, 4).copy()
            xyzi[:, :3] += rng.normal(0.0, 0.01, (len(xyzi), 3)).astype("<f4")
            kf.scan.xyzi = xyzi.tobytes()
        else:
            request.observations.agent_id = agent_id
            for dynamic in request.observations.dynamic_objects:
                if dynamic.stamp > 0:
                    dynamic.stamp += stamp_offset_s
        out.append((t, request))
    return out


def _replay_process(recording_path: str, vehicles: list[tuple], start_at: float, pace: bool, results) -> None:
    """One sender process: its vehicles (agent id, token, delay, drive, seed, addresses), each on a thread of its
    own with its own AgentClient; the variants are made before the start time."""
    from ingest.client import AgentClient

    recording = pickle.loads(Path(recording_path).read_bytes())
    drives, first_stamps = recording["drives"], recording["first_stamps"]
    schedules = [_variant(drives[drive], agent_id, np.random.default_rng(seed),
                          start_at + delay - first_stamps[drive]) for agent_id, _, delay, drive, seed, _ in vehicles]

    def one(vehicle, schedule, out):
        agent_id, token, delay, _, _, addresses = vehicle
        with AgentClient(addresses, agent_id, token, max_attempts=None, retry_timeout_s=None) as client:
            client.register(timeout=60)
            begin = start_at + delay
            time.sleep(max(0.0, begin - time.time()))
            first = time.time()
            for t, request in schedule:
                if pace and (wait := begin + t - time.time()) > 0:
                    time.sleep(wait)
                client.send(request)
            flushed = client.flush(600)
            out.append({"agent": agent_id, "first_send": first, "done": time.time(), "flushed": flushed,
                        "acked": client.stats.acked, "rejected": len(client.stats.rejected),
                        "failovers": client.stats.failovers, "latencies": list(client.stats.ack_latencies_s)})

    out: list = []
    threads = [threading.Thread(target=one, args=(v, s, out)) for v, s in zip(vehicles, schedules)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    results.put(out)


def _start_servers(config: str, db: str, folder: Path) -> tuple[list[int], list[str], callable]:
    """(server pids, ingest addresses, stop) for a configuration on a database at the migration head."""
    from urbansg import topology
    from urbansg.procs import free_port, wait_healthy

    if config == "one":
        address = f"127.0.0.1:{free_port()}"
        log = open(folder / "one.log", "w")
        process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", db, "--listen", address],
                                   stdout=log, stderr=subprocess.STDOUT)
        wait_healthy(address, process, 60)

        def stop():
            process.terminate()
            process.wait(60)
            log.close()
        return [process.pid], [address], stop
    layout = topology.up(db, folder, ingest=int(config[1:]))
    ingest = [s["address"] for s in layout["servers"] if "ingest" in s["roles"]]
    return [s["pid"] for s in layout["servers"]], ingest, lambda: topology.down(folder)


def _wait_settled(db: str, n_keyframes: int, timeout_s: float) -> float:
    """Until the SLAM worker has consumed every keyframe and the builder has built on its newest revision."""
    from graph_store import open_store

    deadline = time.monotonic() + timeout_s
    with open_store(db) as store:
        while time.monotonic() < deadline:
            latest = store.latest_pose_revision()
            if latest is not None and latest.diagnostics.get("consumed_arrival", 0) >= n_keyframes:
                built = store.graph_revisions()
                if built and max(r.pose_revision or 0 for r in built) >= latest.revision:
                    return time.monotonic()
            time.sleep(0.5)
    return time.monotonic()


def _role_of(cmdline: str) -> str | None:
    for mark, role in (("urbansg.cli slam ", "slam"), ("urbansg.cli scenegraph ", "builder"),
                       ("urbansg.cli serve ", "ingest+query"), ("postgres", "database")):
        if mark in f"{cmdline} ":
            return role
    return None


def _cpu_by_role(pids) -> dict[str, float]:
    """CPU seconds so far of the servers' processes by what they do, and of the PostgreSQL server (every backend:
    this machine runs nothing else on it)."""
    from urbansg.procs import cpu_by_command

    return cpu_by_command([*pids, _postmaster_pid()], _role_of)


def _postmaster_pid() -> int:
    import psycopg

    from bench.ingest import PG_ADMIN

    with psycopg.connect(PG_ADMIN) as conn:
        data = conn.execute("SHOW data_directory").fetchone()[0]
    return int(Path(data, "postmaster.pid").read_text().split()[0])


def _slam_stages(diagnostics: list[dict], n_keyframes: int) -> dict[str, float]:
    """The SLAM worker's own time per keyframe by stage (its revisions' timings_ms), and per batch in all."""
    totals: dict[str, float] = {"batch": sum(d.get("batch_ms", 0.0) for d in diagnostics)}
    for d in diagnostics:
        for stage, ms in d.get("timings_ms", {}).items():
            totals[stage] = totals.get(stage, 0.0) + ms
    return {k: round(v / max(1, n_keyframes), 2) for k, v in sorted(totals.items(), key=lambda kv: -kv[1])}


def _is_keyframe(raw: bytes) -> bool:
    from urbansg.v1 import ingest_pb2

    return ingest_pb2.IngestRequest.FromString(raw).HasField("keyframe")


def _percentiles(values, *qs) -> list[float | None]:
    values = [v for v in values if v is not None]
    return [float(np.percentile(values, q)) if values else None for q in qs]


def run_one(recording: dict, recording_path: Path, config: str, n_agents: int, pace: bool, laps: int,
            stagger_s: float, keep_db: bool = False) -> dict:
    from bench.ingest import postgres_url
    from graph_store import open_store
    from graph_store.migrate import upgrade_to_head
    from graph_store.report_reads import placement_times, scene_graph_lags, slam_diagnostics
    drives = recording["drives"]
    lap_s = max(t for d in drives for t, _ in d) + 2.0
    keyframes_of = [sum(1 for _, raw in d if _is_keyframe(raw)) for d in drives]
    vehicles = []  # (agent id, token, delay, drive, seed); addresses come with the servers
    for lap in range(laps):
        for k in range(n_agents):
            agent_id = f"car{k:02d}" + (f"l{lap}" if laps > 1 else "")
            delay = k * stagger_s + (lap * lap_s if pace else 0.0)
            vehicles.append((agent_id, secrets.token_hex(8), delay, k % len(drives), 1000 * lap + k))
    n_keyframes = sum(keyframes_of[v[3]] for v in vehicles)
    db, drop = postgres_url()
    folder = Path(tempfile.mkdtemp(prefix=f"fleet-{config}-"))
    os.environ["URBANSG_TOKENS"] = ",".join(f"{v[0]}={v[1]}" for v in vehicles) + ",*analyst=unused"
    try:
        upgrade_to_head(db)
        pids, addresses, stop = _start_servers(config, db, folder)
        try:
            cpu0, load0 = _cpu_by_role(pids), os.getloadavg()
            start_at = time.time() + 10.0 + 0.2 * len(vehicles)  # after every sender has made its variants
            context = mp.get_context("spawn")
            results = context.Queue()
            senders = []
            for w in range(2):  # two sender processes, each running its share of the vehicles in threads
                mine = [(*v, addresses[i % len(addresses):] + addresses[:i % len(addresses)])
                        for i, v in enumerate(vehicles) if i % 2 == w]
                process = context.Process(target=_replay_process, args=(str(recording_path), mine, start_at, pace,
                                                                       results))
                process.start()
                senders.append(process)
            agents = [a for _ in senders for a in results.get()]
            for process in senders:
                process.join()
            sent_end = max(a["done"] for a in agents)
            _wait_settled(db, n_keyframes, 300.0)
            settle_s = time.time() - sent_end
            cpu = {role: seconds - cpu0.get(role, 0.0) for role, seconds in _cpu_by_role(pids).items()}
            load1 = os.getloadavg()
        finally:
            stop()
        with open_store(db) as store:
            placed = placement_times(store)
            lags = scene_graph_lags(store)
            slam = slam_diagnostics(store)
    finally:
        if keep_db:  # the builder's input for bench.builder_replay
            print(f"kept database {db}", flush=True)
        else:
            drop()
    first = min(a["first_send"] for a in agents)
    waits = [None if p is None else p - t for _, t, p in placed]
    quarters = np.array_split(np.arange(len(waits)), 4)
    return {
        "config": config, "agents": n_agents, "laps": laps, "rate": "real" if pace else "max",
        "keyframes": n_keyframes, "stored": len(placed), "unplaced": sum(1 for w in waits if w is None),
        "acked_messages": sum(a["acked"] for a in agents), "rejected": sum(a["rejected"] for a in agents),
        "keyframes_per_s": n_keyframes / (sent_end - first),
        "ack_ms": [None if v is None else v * 1000 for v in _percentiles(
            [x for a in agents for x in a["latencies"]], 50, 99)],
        "pose_s": _percentiles(waits, 50, 99),
        "pose_s_by_quarter": [dict(zip(("keyframes", "p50", "p99"), (int(q[-1]) + 1, *_percentiles(
            [waits[i] for i in q], 50, 99)))) for q in quarters if len(q)],
        "graph_lag_s": _percentiles([None if b is None else b - t for _, t, b in lags], 50, 99),  # of those built on
        "unbuilt_pose_revisions": sum(1 for *_, b in lags if b is None),  # when settling timed out
        "cpu_ms_per_keyframe": 1000 * sum(v for k, v in cpu.items() if k != "database") / max(1, n_keyframes),
        "cpu_ms_per_keyframe_by_role": {k: round(1000 * v / max(1, n_keyframes), 1) for k, v in sorted(cpu.items())},
        "settle_s": settle_s,
        "slam_ms_per_keyframe": _slam_stages(slam, n_keyframes),
        "slam_loop_edges": sum(len(d.get("loop_edges", ())) for d in slam),
        "slam_batches": len(slam),
        "load": [round(v, 2) for v in (*load0, *load1)],
    }


def _fmt(v, unit="", digits=2):
    return "-" if v is None else f"{v:.{digits}f}{unit}"


def _roles(row: dict) -> str:
    return ", ".join(f"{k} {v:.0f}" for k, v in row.get("cpu_ms_per_keyframe_by_role", {}).items())


def print_table(rows: list[dict]) -> None:
    print("| config | agents | rate | keyframes | kf/s | ack p50 / p99 | kf-to-pose p50 / p99 | vs 3 s cadence | "
          "graph lag p50 / p99 | server CPU / kf | unplaced | kf-to-pose p50 by quarter |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        p50, p99 = r["pose_s"]
        print(f"| {r['config']} | {r['agents']} x {r['laps']} | {r['rate']} | {r['keyframes']} | "
              f"{r['keyframes_per_s']:.1f} | {_fmt(r['ack_ms'][0], ' ms', 0)} / {_fmt(r['ack_ms'][1], ' ms', 0)} | "
              f"{_fmt(p50, ' s')} / {_fmt(p99, ' s')} | {_fmt(None if p99 is None else p99 / REFERENCE_CADENCE_S, 'x')} | "
              f"{_fmt(r['graph_lag_s'][0], ' s')} / {_fmt(r['graph_lag_s'][1], ' s')} | "
              f"{r['cpu_ms_per_keyframe']:.0f} ms ({_roles(r)}) | {r['unplaced']} | "
              + ", ".join(f"{_fmt(q['p50'], ' s')}" for q in r["pose_s_by_quarter"]) + " |")


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="3,10,30")
    parser.add_argument("--configs", default="one,r1,r2")
    parser.add_argument("--rate", choices=("real", "max"), default="real")
    parser.add_argument("--laps", type=int, default=1, help="each vehicle's drive this many times (new ids)")
    parser.add_argument("--stagger", type=float, default=0.5, help="seconds between the vehicles' starts")
    parser.add_argument("--recording", type=Path, default=RECORDING)
    parser.add_argument("--json", type=Path, help="also write the rows here")
    parser.add_argument("--keep-db", action="store_true", help="keep each run's database (bench.builder_replay)")
    args = parser.parse_args(argv)
    recording = pickle.loads(args.recording.read_bytes()) if args.recording.exists() else record(args.recording)
    rows = []
    for n in (int(v) for v in args.agents.split(",")):
        for config in args.configs.split(","):
            print(f"-- {config}: {n} agents x {args.laps} laps at {args.rate} rate", flush=True)
            rows.append(run_one(recording, args.recording, config, n, args.rate == "real", args.laps, args.stagger,
                                args.keep_db))
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "pose_s_by_quarter"}), flush=True)
    print(f"\nmachine: {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}; recording {args.recording} "
          f"({sum(len(d) for d in recording['drives'])} messages of 3 drives)")
    print_table(rows)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main()
