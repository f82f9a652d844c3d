"""A multi-process deployment on one machine, for tests and demos (docs/DEPLOY.md): ingest replicas, a query
server and two worker servers (the second stands by) on one PostgreSQL database, and optionally a hot standby of
that database with the query server on it.

    python -m urbansg.topology up --db postgresql://postgres@127.0.0.1:5432/fleet --dir /tmp/fleet [--ingest 2]
    python -m urbansg.topology up --standby --dir /tmp/fleet        # a primary and a standby cluster of its own
    python -m urbansg.topology down --dir /tmp/fleet

``up`` upgrades the schema, starts each server detached (its own session, so it outlives this command), waits for
each to answer SERVING and writes ``DIR/topology.json`` (roles, addresses, pids, logs, clusters); ``down`` SIGTERMs
them, waits, and removes the clusters ``up`` made. Without ``--db`` it makes a primary cluster (urbansg.pgcluster);
``--standby`` makes a streaming standby of the database's cluster (which must allow replication connections from
here) and runs the query server there. The agents' tokens are ``URBANSG_TOKENS`` as for `urbansg serve`.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from urllib.parse import urlsplit

from urbansg import pgcluster
from urbansg.core.errors import ConfigError
from urbansg.procs import free_port, wait_healthy

LAYOUT_FILE = "topology.json"


def plan(ingest: int, standby: bool = False) -> list[tuple[str, str, bool]]:
    """(name, roles, on the standby) of each server: the ingest replicas (without a standby the first also answers
    queries), the query server on the standby, then two worker servers."""
    servers = [(f"ingest{i}", "ingest,query" if i == 0 and not standby else "ingest", False) for i in range(ingest)]
    servers += [("query0", "query", True)] if standby else []
    return servers + [("workers0", "slam,scenegraph", False), ("workers1", "slam,scenegraph", False)]


def up(db: str | None, folder: Path, ingest: int = 2, standby: bool = False, timeout_s: float = 60.0) -> dict:
    if db is not None and not db.startswith("postgresql"):
        raise ConfigError("a topology of several servers needs PostgreSQL (--db postgresql://...): DuckDB allows "
                          "one process per database file")
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / LAYOUT_FILE).exists():
        raise ConfigError(f"{folder / LAYOUT_FILE} exists: run `down --dir {folder}` first")
    layout = {"db": db, "standby_db": None, "servers": [], "clusters": []}
    try:
        if db is None:
            primary = pgcluster.create_primary(f"urbansg{free_port()}", free_port(), ("urbansg",))
            layout["clusters"].append(asdict(primary))
            layout["db"] = db = primary.url("urbansg")
        subprocess.run([sys.executable, "-m", "urbansg.cli", "db", "upgrade", "--db", db], check=True,
                       stdout=subprocess.DEVNULL)
        if standby:
            replica = pgcluster.create_standby(f"urbansg{free_port()}", free_port(), db)
            layout["clusters"].append(asdict(replica))
            layout["standby_db"] = replica.url(urlsplit(db).path.lstrip("/") or "postgres")
        for name, roles, on_standby in plan(ingest, standby):
            address = f"127.0.0.1:{free_port()}"
            log = folder / f"{name}.log"
            url = layout["standby_db"] if on_standby else db
            process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", url, "--listen",
                                        address, "--roles", roles], stdout=open(log, "w"), stderr=subprocess.STDOUT,
                                       start_new_session=True)
            layout["servers"].append({"name": name, "roles": roles, "db": url, "address": address,
                                      "pid": process.pid, "log": str(log)})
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
    """Stop the servers, then remove the clusters the layout made (the standby first)."""
    try:
        return _stop_servers(layout, timeout_s)
    finally:
        for cluster in reversed(layout.get("clusters", [])):
            pgcluster.drop(pgcluster.Cluster(**cluster))


def _stop_servers(layout: dict, timeout_s: float) -> int:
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
    start.add_argument("--db", help="postgresql://... (one database for every server; default: a new cluster)")
    start.add_argument("--standby", action="store_true",
                       help="a hot standby of the database's cluster, with the query server on it")
    start.add_argument("--dir", required=True, type=Path, help="where the layout and the servers' logs go")
    start.add_argument("--ingest", type=int, default=2, help="ingest replicas (default 2)")
    stop = commands.add_parser("down", help="stop the servers DIR/topology.json names")
    stop.add_argument("--dir", required=True, type=Path)
    args = parser.parse_args(argv)
    try:
        if args.command == "up":
            layout = up(args.db, args.dir, args.ingest, args.standby)
            for server in layout["servers"]:
                print(f"{server['name']:10} {server['address']:21} {server['roles']:18} pid {server['pid']}")
            ingest = ",".join(s["address"] for s in layout["servers"] if "ingest" in s["roles"])
            print(f"primary: {layout['db']}" + (f"   standby: {layout['standby_db']}" if layout["standby_db"] else ""))
            print(f"agents: urbansg agent --server {ingest} ...   stop: python -m urbansg.topology down --dir {args.dir}")
        else:
            print(f"stopped {down(args.dir)} servers")
    except (ConfigError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
