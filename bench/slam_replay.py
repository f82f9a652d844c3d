"""Replay a store's keyframes into a fresh SLAM worker in another arrival order, and print which maps joined, the
loop edges per agent pair and, against the simulator's ground truth, how many loops are wrong: whether a join
depends on the order in which keyframes reach the worker (docs/SLAM.md, "Arrival order").

    .venv/bin/python -m bench.slam_replay demo-out/urbansg.duckdb [--order arrival|stamp|lag] [--seeds 5]

``lag``: each agent's keyframes arrive in its own order, delayed by a random lag per agent (0 .. ``--max-lag`` s),
one replay per seed; the world is the demo's showcase unless ``--spec`` names the run's simulation.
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
from urbansg.evaluation.slam_sim import lagged_order

WRONG_M, WRONG_DEG = 1.0, 3.0  # the evaluation's limits (urbansg.evaluation.report)


def stored_keyframes(url: str) -> list:
    with open_store(url, read_only=True) as store:
        out, after = [], 0
        while batch := store.keyframes_after(after, limit=500):
            out += batch
            after = batch[-1].arrival
    return out


def replay(keyframes: list, url: str, chunk: int = 10) -> tuple[dict, list]:
    """(agent -> map id, the loop edges) after feeding ``keyframes`` in this order."""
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
        edges = list(slam_tables.loop_edges(store))
    return {a.agent_id: a.map_id for a in latest.agents}, edges


def ground_truth(spec: str, keyframes: list) -> dict:
    """(agent, seq) -> T_world_lidar from the simulation (the stored stamps are the simulator's plus one offset)."""
    from urbansg.sources.spec import build_simulation

    sim = build_simulation(spec, cameras=0)
    index = {sim.agent_id(i): i for i in range(sim.n_agents)}
    first = min((k for k in keyframes if k.seq == 0), key=lambda k: index[k.agent_id])
    offset = first.stamp - float(sim.stamps(index[first.agent_id])[0])
    return {(k.agent_id, k.seq): sim.gt_T_world_lidar(index[k.agent_id], k.stamp - offset) for k in keyframes}


def summary(maps: dict, edges: list, gt: dict | None) -> list[str]:
    from urbansg.evaluation.report import loop_edge_error

    counts = Counter((e.target_agent, e.source_agent, e.joined) for e in edges)
    lines = [f"maps: {maps}"]
    for (target, source, joined), n in sorted(counts.items()):
        lines.append(f"  {target} <- {source}: {n}{' (joined the maps)' if joined else ''}")
    if gt is not None:
        errors = [loop_edge_error(e, gt) for e in edges]
        wrong = [(e.target, e.source, round(t, 2), round(r, 1)) for e, (t, r) in zip(edges, errors)
                 if t > WRONG_M or r > WRONG_DEG]
        lines.append(f"  wrong loops (> {WRONG_M:g} m or {WRONG_DEG:g} deg): {len(wrong)} {wrong[:5]}")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", help="DuckDB file of a run (e.g. demo-out/urbansg.duckdb)")
    parser.add_argument("--order", choices=("arrival", "stamp", "lag"), default="arrival")
    parser.add_argument("--seeds", type=int, default=5, help="replays with --order lag (seeds 0..N-1)")
    parser.add_argument("--max-lag", type=float, default=20.0, help="largest lag of an agent (s) with --order lag")
    parser.add_argument("--spec", default=None, help="the run's simulation (default: the demo's showcase); "
                                                     "'none' skips the ground truth")
    parser.add_argument("--out", default="/tmp/slam-replay")
    args = parser.parse_args()
    keyframes = stored_keyframes(f"duckdb:///{Path(args.store).resolve()}")
    if args.spec is None:
        from urbansg.demo import DemoConfig
        args.spec = DemoConfig().spec()
    gt = None if args.spec == "none" else ground_truth(args.spec, keyframes)
    orders = {"arrival": [keyframes], "stamp": [sorted(keyframes, key=lambda k: (k.stamp, k.agent_id))],
              "lag": [lagged_order(keyframes, s, args.max_lag) for s in range(args.seeds)]}[args.order]
    joined = 0
    for i, order in enumerate(orders):
        out = Path(args.out) / str(i)
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        maps, edges = replay(order, f"duckdb:///{out / 'replay.duckdb'}")
        joined += len(set(maps.values())) == 1
        print(f"{len(order)} keyframes in {args.order} order{f' (seed {i})' if args.order == 'lag' else ''}; "
              + "\n".join(summary(maps, edges, gt)), flush=True)
    print(f"all maps joined in {joined} of {len(orders)} orders")


if __name__ == "__main__":
    main()
