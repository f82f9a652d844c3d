"""A multi-process deployment on one machine, for tests and demos (docs/DEPLOY.md): ingest replicas, a query
server and two worker servers (the second stands by) on one PostgreSQL database.

    python -m urbansg.topology up --db postgresql://postgres@127.0.0.1:5432/fleet --dir /tmp/fleet [--ingest 2]
    python -m urbansg.topology down --dir /tmp/fleet

``up`` upgrades the schema, starts each server detached (its own session, so it outlives this command), waits for
each to answer SERVING and writes ``DIR/topology.json`` (roles, addresses, pids, logs); ``down`` SIGTERMs them and
waits. The agents' tokens are ``URBANSG_TOKENS`` as for `urbansg serve`.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from urbansg.core.errors import ConfigError
from urbansg.procs import free_port, wait_healthy

LAYOUT_FILE = "topology.json"


def plan(ingest: int) -> list[tuple[str, str]]:
    """(name, roles) of each server: the ingest replicas (the first also answers queries), then two worker servers."""
    servers = [(f"ingest{i}", "ingest,query" if i == 0 else "ingest") for i in range(ingest)]
    return servers + [("workers0", "slam,scenegraph"), ("workers1", "slam,scenegraph")]


def up(db: str, folder: Path, ingest: int = 2, timeout_s: float = 60.0) -> dict:
    if not db.startswith("postgresql"):
        raise ConfigError("a topology of several servers needs PostgreSQL (--db postgresql://...): DuckDB allows "
                          "one process per database file")
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / LAYOUT_FILE).exists():
        raise ConfigError(f"{folder / LAYOUT_FILE} exists: run `down --dir {folder}` first")
    subprocess.run([sys.executable, "-m", "urbansg.cli", "db", "upgrade", "--db", db], check=True,
                   stdout=subprocess.DEVNULL)
    layout = {"db": db, "servers": []}
    try:
        for name, roles in plan(ingest):
            address = f"127.0.0.1:{free_port()}"
            log = folder / f"{name}.log"
            process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", db, "--listen", address,
                                        "--roles", roles], stdout=open(log, "w"), stderr=subprocess.STDOUT,
                                       start_new_session=True)
            layout["servers"].append({"name": name, "roles": roles, "address": address, "pid": process.pid,
                                      "log": str(log)})
            wait_healthy(address, process, timeout_s)
    except BaseException:
        _stop(layout)
        raise
    (folder / LAYOUT_FILE).write_text(json.dumps(layout, indent=2))
    return layout


def down(folder: Path, timeout_s: float = 30.0) -> int:
    path = folder / LAYOUT_FILE
    if not path.exists():
        raise ConfigError(f"no {path}: nothing was brought up there")
    stopped = _stop(json.loads(path.read_text()), timeout_s)
    path.unlink()
    return stopped


def _stop(layout: dict, timeout_s: float = 30.0) -> int:
    pids = [s["pid"] for s in layout["servers"]]
    for pid in pids:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(_running(pid) for pid in pids):
        time.sleep(0.1)
    for pid in pids:
        if _running(pid):
            os.kill(pid, signal.SIGKILL)
    return len(pids)


def _running(pid: int) -> bool:
    try:
        os.waitpid(pid, os.WNOHANG)  # reaps it if it is our child
    except ChildProcessError:
        pass
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    start = commands.add_parser("up", help="start the servers and write DIR/topology.json")
    start.add_argument("--db", required=True, help="postgresql://... (one database for every server)")
    start.add_argument("--dir", required=True, type=Path, help="where the layout and the servers' logs go")
    start.add_argument("--ingest", type=int, default=2, help="ingest replicas (default 2)")
    stop = commands.add_parser("down", help="stop the servers DIR/topology.json names")
    stop.add_argument("--dir", required=True, type=Path)
    args = parser.parse_args(argv)
    try:
        if args.command == "up":
            layout = up(args.db, args.dir, args.ingest)
            for server in layout["servers"]:
                print(f"{server['name']:10} {server['address']:21} {server['roles']:18} pid {server['pid']}")
            ingest = ",".join(s["address"] for s in layout["servers"] if "ingest" in s["roles"])
            print(f"agents: urbansg agent --server {ingest} ...   stop: python -m urbansg.topology down --dir {args.dir}")
        else:
            print(f"stopped {down(args.dir)} servers")
    except (ConfigError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
