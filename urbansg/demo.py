"""The main job (``make demo``): the server on embedded DuckDB (hosting the SLAM worker and the
scene-graph builder), agent processes streaming over gRPC, then a summary of what was stored.

For now the agents stream *generated* keyframes (a synthetic drive past walls and poles); the
simulator and the agent pipeline replace them in a later issue, with the same command.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from urbansg.procs import free_port, wait_healthy


def synthetic_keyframe(rng: np.random.Generator, n_points: int = 20_000) -> np.ndarray:
    """A street-like scan in the sensor frame: ground, two building walls, a few poles."""
    n_ground, n_wall = n_points // 2, n_points // 5
    ground = np.column_stack([rng.uniform(-40, 40, n_ground), rng.uniform(-8, 8, n_ground),
                              rng.normal(-1.8, 0.02, n_ground)])
    walls = np.column_stack([rng.uniform(-40, 40, 2 * n_wall), np.repeat([-9.0, 9.0], n_wall),
                             rng.uniform(-1.8, 8, 2 * n_wall)])
    n_poles = n_points - n_ground - 2 * n_wall
    pole_x = rng.choice(np.arange(-35, 36, 10.0), n_poles)
    poles = np.column_stack([pole_x + rng.normal(0, 0.1, n_poles), rng.normal(7, 0.1, n_poles),
                             rng.uniform(-1.8, 4, n_poles)])
    xyz = np.vstack([ground, walls, poles])
    intensity = rng.uniform(0, 1, (len(xyz), 1))
    return np.hstack([xyz, intensity]).astype(np.float32)


def run_generated_agent(address: str, agent_id: str, token: str, n_keyframes: int, seed: int, progress) -> None:
    """One agent process: register, stream keyframes + observations, wait for every ack."""
    from ingest.client import AgentClient, static_observation

    rng = np.random.default_rng(seed)
    heading = rng.uniform(0, 2 * np.pi)
    with AgentClient(address, agent_id, token) as client:
        client.register(f"demo agent {agent_id} (generated keyframes)")
        now = time.time()
        for seq in range(n_keyframes):
            T = np.eye(4)
            yaw = heading + 0.02 * seq
            T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
            T[:3, 3] = (8.0 * seq * np.cos(heading), 8.0 * seq * np.sin(heading), 0.0)
            client.send_keyframe(seq, now + seq * 0.8, T, synthetic_keyframe(rng))
            client.send_observations(seq, 0, static=[static_observation("traffic light", 0.8, (5.0, 7.0, 3.0),
                                                                        (0.4, 0.4, 1.2), "front")])
            progress.put((agent_id, client.stats.acked // 2))
        client.flush(120)
        progress.put((agent_id, client.stats.acked // 2))
        progress.put((agent_id, None if not client.stats.rejected else client.stats.rejected[0].message))


def run_demo(n_agents: int = 3, keyframes_per_agent: int = 40, out_dir: str = "demo-out") -> None:
    from rich.console import Console
    from rich.progress import Progress

    from graph_store.migrate import upgrade_to_head

    console = Console()
    out = Path(out_dir)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    db_url = f"duckdb:///{(out / 'urbansg.duckdb').resolve()}"
    upgrade_to_head(db_url)
    agents = {f"agent{i + 1}": secrets.token_hex(16) for i in range(n_agents)}
    reader_token = secrets.token_hex(16)
    port = free_port()
    env = {**os.environ, "URBANSG_TOKENS": ",".join(f"{a}={t}" for a, t in agents.items()) + f",*demo={reader_token}"}
    log_file = open(out / "server.log", "w")
    server = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", db_url,
                               "--listen", f"127.0.0.1:{port}"], env=env, stdout=log_file, stderr=subprocess.STDOUT)
    started = time.monotonic()
    try:
        wait_healthy(f"127.0.0.1:{port}", server)
        console.print(f"server up on 127.0.0.1:{port} ({db_url}); {n_agents} agents streaming generated keyframes")
        _stream_agents(agents, port, keyframes_per_agent, console, Progress)
        _wait_for_slam(f"127.0.0.1:{port}", reader_token, n_agents * keyframes_per_agent, console)
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(60)
        log_file.close()
    _print_summary(db_url, console, time.monotonic() - started)


def _stream_agents(agents: dict[str, str], port: int, n: int, console, progress_cls) -> None:
    ctx = mp.get_context("spawn")
    progress_queue = ctx.Queue()
    processes = [ctx.Process(target=run_generated_agent, args=(f"127.0.0.1:{port}", agent, token, n, i, progress_queue))
                 for i, (agent, token) in enumerate(agents.items())]
    for process in processes:
        process.start()
    finished: dict[str, str | None] = {}
    with progress_cls(console=console) as progress:
        bars = {agent: progress.add_task(f"{agent} keyframes acked", total=n) for agent in agents}
        while len(finished) < len(agents):
            agent, value = progress_queue.get(timeout=300)
            if isinstance(value, int):
                progress.update(bars[agent], completed=value)
            else:
                finished[agent] = value
    for process in processes:
        process.join(30)
    failures = {a: m for a, m in finished.items() if m}
    if failures:
        raise SystemExit(f"agents reported rejected messages: {failures}")


def _wait_for_slam(address: str, token: str, n_keyframes: int, console, timeout_s: float = 120.0) -> None:
    """Follow the transforms stream until the SLAM worker has placed every keyframe, then let the builder catch up."""
    import grpc

    from ingest.client import channel_for
    from urbansg.v1 import transforms_pb2, transforms_pb2_grpc

    placed: set[tuple[str, int]] = set()
    stub = transforms_pb2_grpc.TransformsServiceStub(channel_for(address, token))
    stream = stub.Subscribe(transforms_pb2.SubscribeTransformsRequest(), timeout=timeout_s)
    try:
        with console.status("waiting for the SLAM worker") as status:
            for revision in stream:
                placed |= {(k.agent_id, k.seq) for k in revision.keyframes}
                status.update(f"SLAM worker: revision {revision.revision}, {len(placed)}/{n_keyframes} keyframes placed")
                if len(placed) >= n_keyframes:
                    break
    except grpc.RpcError as error:
        if error.code() != grpc.StatusCode.DEADLINE_EXCEEDED:
            raise
        console.print(f"[yellow]the SLAM worker placed {len(placed)}/{n_keyframes} keyframes within {timeout_s:g} s")
    finally:
        stream.cancel()
    time.sleep(3.0)  # the scene-graph builder polls every second


def _print_summary(db_url: str, console, wall_s: float) -> None:
    from rich.table import Table

    from graph_store import open_store
    from graph_store.readonly import run_readonly_query

    result = run_readonly_query(db_url, (
        "SELECT k.agent_id, count(*) AS keyframes, min(k.seq) AS first_seq, max(k.seq) AS last_seq, "
        "sum(k.n_points) AS points, round(sum(octet_length(k.scan_xyzi)) / 1e6, 1) AS scan_mb, "
        "(SELECT count(*) FROM observations o WHERE o.agent_id = k.agent_id) AS observations "
        "FROM keyframes k GROUP BY k.agent_id ORDER BY k.agent_id"))
    table = Table(title="stored keyframes per agent")
    for column in result.columns:
        table.add_column(column, justify="right")
    for row in result.rows:
        table.add_row(*map(str, row))
    console.print(table)
    with open_store(db_url) as store:
        total = sum(store.keyframe_counts().values())
        revisions = store.latest_pose_revision()
        objects = len(store.nodes_as_of(layer="static"))
        events = len(store.events())
    console.print(f"{total} keyframes in {wall_s:.1f} s; pose-graph revision {revisions.revision if revisions else 0}, "
                  f"{objects} static objects, {events} scene-graph events. Query it yourself:\n"
                  f"  urbansg query --db {db_url} \"SELECT agent_id, seq, stamp, odom_tx, odom_ty FROM keyframes LIMIT 5\"")
