"""Replay a store's keyframes into a fresh SLAM worker, in their arrival order or by stamp, and print which maps
joined and the loop edges per agent pair: the arrival order alone decides some joins (docs/SLAM.md, "Arrival order").

    .venv/bin/python -m bench.slam_replay demo-out/urbansg.duckdb [--order arrival|stamp] [--out /tmp/slam-replay]
"""
from __future__ import annotations

import argparse
import dataclasses
import shutil
from collections import Counter
from pathlib import Path

from graph_store import open_store, slam_tables
from graph_store.migrate import upgrade_to_head
from slam.worker import SlamWorker
from urbansg.core.config import load_settings


def stored_keyframes(url: str) -> list:
    with open_store(url, read_only=True) as store:
        out, after = [], 0
        while batch := store.keyframes_after(after, limit=500):
            out += batch
            after = batch[-1].arrival
    return out


def replay(keyframes: list, url: str, chunk: int = 10) -> tuple[dict, Counter]:
    """(agent -> map id, loop edges per (target agent, source agent, joined)) after feeding ``keyframes`` in order."""
    upgrade_to_head(url)
    with open_store(url) as store:
        for agent in sorted({k.agent_id for k in keyframes}):
            store.register_agent(agent)
        worker = SlamWorker(store, load_settings().slam)
        for i in range(0, len(keyframes), chunk):
            store.write_ingest([dataclasses.replace(k, arrival=None) for k in keyframes[i:i + chunk]])
            while worker.step():
                pass
        latest = store.latest_pose_revision()
        edges = Counter((e.target_agent, e.source_agent, e.joined) for e in slam_tables.loop_edges(store))
    return {a.agent_id: a.map_id for a in latest.agents}, edges


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", help="DuckDB file of a run (e.g. demo-out/urbansg.duckdb)")
    parser.add_argument("--order", choices=("arrival", "stamp"), default="arrival")
    parser.add_argument("--out", default="/tmp/slam-replay")
    args = parser.parse_args()
    keyframes = stored_keyframes(f"duckdb:///{Path(args.store).resolve()}")
    if args.order == "stamp":
        keyframes.sort(key=lambda k: k.stamp)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    maps, edges = replay(keyframes, f"duckdb:///{out / 'replay.duckdb'}")
    print(f"{len(keyframes)} keyframes in {args.order} order; maps: {maps}")
    for (target, source, joined), n in sorted(edges.items()):
        print(f"  {target} <- {source}: {n}{' (joined the maps)' if joined else ''}")


if __name__ == "__main__":
    main()
