"""Replay a store's keyframes into a fresh SLAM worker in another arrival order, and print which maps joined, the
loop edges per agent pair and, against the simulator's ground truth, how many loops are wrong: whether a join
depends on the order in which keyframes reach the worker (docs/SLAM.md, "Arrival order").

    .venv/bin/python -m bench.slam_replay demo-out/urbansg.duckdb [--order arrival|stamp|lag] [--seeds 5]

``lag``: each agent's keyframes arrive in its own order, delayed by a random lag per agent (0 .. ``--max-lag`` s),
one replay per seed; the world is the demo's showcase unless ``--spec`` names the run's simulation.

Against the ground truth, each replay also prints the loop closures' precision (right / accepted; wrong: more than
1 m or 3 deg off the true relative pose) and recall over *revisits*: keyframes within ``--revisit-m`` (5 m) of a
keyframe of another agent, or of their own agent's from at least ``--revisit-travel-m`` (50 m of driving) earlier,
counted as found when an accepted loop edge touches the keyframe or one of its ``--revisit-slack`` neighbours in its
agent's sequence (a loop closure is made once per stretch of a revisit, not at every keyframe of it). And the Scan
Context query and GICP verification cost per keyframe, from the worker's own timings in its revisions (wall
clock), and the verification's process CPU time per keyframe (``verification_cpu``: ``SlamEngine._verify`` and
``_confirm_join`` timed with ``time.process_time``, the same calls whose wall time the worker reports; on a shared
machine the CPU figure is the one to compare) with the number of GICP verifications.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from collections import Counter
from contextlib import contextmanager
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


@contextmanager
def verification_cpu():
    """Process CPU seconds spent in the engine's verification entry points while the block runs: yields a dict
    whose "s" grows. Wraps the methods of the class, so it measures old and new engine code alike."""
    import slam.engine
    from slam.engine import SlamEngine

    spent = {"s": 0.0, "gicp": 0}
    verify_loop = slam.engine.verify_loop

    def counted(*args, **kwargs):
        spent["gicp"] += 1
        return verify_loop(*args, **kwargs)

    originals = {name: getattr(SlamEngine, name) for name in ("_verify", "_confirm_join")}

    def timed(method):
        def wrapper(*args, **kwargs):
            t0 = time.process_time()
            try:
                return method(*args, **kwargs)
            finally:
                spent["s"] += time.process_time() - t0
        return wrapper

    for name, method in originals.items():
        setattr(SlamEngine, name, timed(method))
    slam.engine.verify_loop = counted
    try:
        yield spent
    finally:
        for name, method in originals.items():
            setattr(SlamEngine, name, method)
        slam.engine.verify_loop = verify_loop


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


def revisits(gt: dict, radius_m: float, min_travel_m: float) -> set:
    """The keyframes (agent, seq) where a loop closure is possible (see the module docstring): both keyframes of a
    close pair of two agents, the later one of a close pair of one agent far apart along its drive."""
    import numpy as np
    from scipy.spatial import cKDTree

    keys = sorted(gt)  # by agent, then seq
    xy = np.array([gt[k][:2, 3] for k in keys])
    travel = np.zeros(len(keys))
    for i in range(1, len(keys)):
        if keys[i][0] == keys[i - 1][0]:
            travel[i] = travel[i - 1] + float(np.linalg.norm(xy[i] - xy[i - 1]))
    out = set()
    for i, j in cKDTree(xy).query_pairs(radius_m):
        if keys[i][0] != keys[j][0]:
            out |= {keys[i], keys[j]}
        elif abs(travel[i] - travel[j]) >= min_travel_m:
            out.add(keys[max(i, j)])
    return out


def loop_recall(edges: list, places: set, slack: int) -> float:
    touched = {k for e in edges for k in (e.target, e.source)}
    found = sum(any((a, s + d) in touched for d in range(-slack, slack + 1)) for a, s in places)
    return found / len(places) if places else float("nan")


def loop_cost_ms(url: str) -> dict:
    """Scan Context and verification milliseconds per keyframe over the replay's revisions."""
    with open_store(url, read_only=True) as store:
        revs = store.pose_revisions_after(0)
    keyframes = sum(r.diagnostics.get("keyframes", 0) for r in revs)
    total = Counter()
    for r in revs:
        total.update(r.diagnostics.get("timings_ms", {}))
    return {k: v / keyframes for k, v in total.items()} if keyframes else {}


def summary(maps: dict, edges: list, gt: dict | None, places: set | None = None, slack: int = 2) -> list[str]:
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
        if places is not None:
            precision = 1 - len(wrong) / len(edges) if edges else float("nan")
            lines.append(f"  loop closures: precision {precision:.3f} ({len(edges) - len(wrong)}/{len(edges)}), recall "
                         f"{loop_recall(edges, places, slack):.3f} over {len(places)} revisit keyframes")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", help="DuckDB file of a run (e.g. demo-out/urbansg.duckdb)")
    parser.add_argument("--order", choices=("arrival", "stamp", "lag"), default="arrival")
    parser.add_argument("--seeds", type=int, default=5, help="replays with --order lag (seeds 0..N-1)")
    parser.add_argument("--max-lag", type=float, default=20.0, help="largest lag of an agent (s) with --order lag")
    parser.add_argument("--spec", default=None, help="the run's simulation (default: the demo's showcase); "
                                                     "'none' skips the ground truth")
    parser.add_argument("--revisit-m", type=float, default=5.0, help="a revisit: keyframes this close (m, truth)")
    parser.add_argument("--revisit-travel-m", type=float, default=50.0,
                        help="... of one agent: at least this much driving apart")
    parser.add_argument("--revisit-slack", type=int, default=2, help="neighbour keyframes that count as found")
    parser.add_argument("--out", default="/tmp/slam-replay")
    parser.add_argument("--edges-out", default=None,
                        help="write each replay's loop edges as JSON lines (to compare two versions of the code)")
    args = parser.parse_args()
    keyframes = stored_keyframes(f"duckdb:///{Path(args.store).resolve()}")
    if args.spec is None:
        from urbansg.demo import DemoConfig
        args.spec = DemoConfig().spec()
    gt = None if args.spec == "none" else ground_truth(args.spec, keyframes)
    places = None if gt is None else revisits(gt, args.revisit_m, args.revisit_travel_m)
    orders = {"arrival": [keyframes], "stamp": [sorted(keyframes, key=lambda k: (k.stamp, k.agent_id))],
              "lag": [lagged_order(keyframes, s, args.max_lag) for s in range(args.seeds)]}[args.order]
    joined = 0
    for i, order in enumerate(orders):
        out = Path(args.out) / str(i)
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        url = f"duckdb:///{out / 'replay.duckdb'}"
        with verification_cpu() as cpu:
            maps, edges = replay(order, url)
        joined += len(set(maps.values())) == 1
        cost = loop_cost_ms(url)
        cost["verification_cpu"] = cpu["s"] * 1e3 / len(order)
        if args.edges_out:
            with open(args.edges_out, "a") as f:
                for e in edges:
                    f.write(json.dumps({"order": i, "target": list(e.target), "source": list(e.source),
                                        "kind": e.kind, "joined": bool(e.joined), "fitness": e.fitness,
                                        "T": [round(float(x), 9) for x in e.T_target_source.ravel()]}) + "\n")
        print(f"{len(order)} keyframes in {args.order} order{f' (seed {i})' if args.order == 'lag' else ''}; "
              + "\n".join(summary(maps, edges, gt, places, args.revisit_slack))
              + "\n  per keyframe: " + ", ".join(f"{k} {v:.1f} ms" for k, v in sorted(cost.items()))
              + f"; {cpu['gicp']} verifications", flush=True)
    print(f"all maps joined in {joined} of {len(orders)} orders")


if __name__ == "__main__":
    main()
