"""Scene-graph builder replay: the builder alone on the recorded input of a fleet run, the same input every time.

    .venv/bin/python -m bench.fleet --agents 10 --configs one --keep-db     # prints "kept database URL"
    .venv/bin/python -m bench.builder_replay URL [--json FILE]

The run's input (agents, keyframes, observations, pose revisions, loop closures) is copied into a fresh database at
the migration head; the builder then steps once per pose revision, seeing only what had arrived when the SLAM worker
wrote it (the revisions up to it, the observation batches received before it: its two discovery reads are capped
at that horizon), then once more with everything. Printed: the builder's own CPU (this process) per keyframe, by
phase, and a digest of everything it wrote (node versions, edges, events without their clock times, members), so
two versions of the builder can be compared on the same input: same digest, same graph. The database server's CPU
is not counted (it is in ``bench.fleet``'s figures).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import time
from collections import Counter
from pathlib import Path

INPUT_TABLES = ("agents", "keyframes", "observation_batches", "observations", "pose_revisions",
                "pose_revision_agents", "keyframe_poses", "slam_loop_edges")  # in foreign-key order
OUTPUT_QUERIES = {  # what the builder wrote, without wall-clock times
    "revisions": "SELECT revision, cause_kind, cause_ref, pose_revision FROM graph_revisions ORDER BY revision",
    "nodes": "SELECT * FROM graph_nodes ORDER BY node_id",
    "versions": "SELECT * FROM graph_node_versions ORDER BY node_id, version",
    "edges": "SELECT * FROM graph_edges ORDER BY edge_id",
    "events": "SELECT event_id, revision, kind, cause_kind, cause_ref, details FROM graph_events ORDER BY event_id",
    "event_nodes": "SELECT * FROM graph_event_nodes ORDER BY event_id, node_id, role",
    "members": "SELECT * FROM graph_node_observations ORDER BY node_id, obs_id, valid_from",
}


def _copy_inputs(source: str, target: str) -> None:
    import psycopg

    with psycopg.connect(source) as src, psycopg.connect(target) as dst:
        for table in INPUT_TABLES:
            with src.cursor().copy(f"COPY {table} TO STDOUT (FORMAT BINARY)") as out, \
                    dst.cursor().copy(f"COPY {table} FROM STDIN (FORMAT BINARY)") as into:
                for chunk in out:
                    into.write(chunk)


def _horizons(url: str) -> list[tuple[int, int]]:
    """(pose revision, largest obs_id received before it was written), per pose revision in order."""
    import psycopg

    with psycopg.connect(url) as conn:
        return [(int(r), int(o or 0)) for r, o in conn.execute(
            "SELECT p.revision, (SELECT max(o.obs_id) FROM observations o JOIN observation_batches b USING "
            "(agent_id, keyframe_seq, batch) WHERE b.received_at <= p.created_at) FROM pose_revisions p "
            "ORDER BY p.revision").fetchall()]


def _digest(url: str) -> tuple[str, dict[str, int]]:
    import psycopg

    h, counts = hashlib.sha256(), {}
    with psycopg.connect(url) as conn:
        for name, sql in OUTPUT_QUERIES.items():
            rows = conn.execute(sql).fetchall()
            counts[name] = len(rows)
            h.update(repr((name, rows)).encode())
    return h.hexdigest(), counts


def _cap_discovery(horizon: dict) -> None:
    """The builder finds pose revisions and observations through these two reads: cap both at ``horizon``."""
    from graph_store import scene_inputs

    revisions_after, observations_after = scene_inputs.pose_revisions_after, scene_inputs.observations_after

    def capped_revisions(conn, after):
        return [r for r in revisions_after(conn, after) if r <= horizon["revision"]]

    def capped_observations(conn, after_obs_id, limit=None, until_obs_id=None, kind=None):
        until = horizon["obs_id"] if until_obs_id is None else min(until_obs_id, horizon["obs_id"])
        return observations_after(conn, after_obs_id, limit, until, kind)

    scene_inputs.pose_revisions_after, scene_inputs.observations_after = capped_revisions, capped_observations


def replay(source: str) -> dict:
    from bench.ingest import postgres_url
    from graph_store import open_store
    from graph_store.migrate import upgrade_to_head
    from scenegraph.builder import SceneGraphBuilder

    target, drop = postgres_url()
    try:
        upgrade_to_head(target)
        _copy_inputs(source, target)
        horizons = _horizons(target)
        horizon = {"revision": 0, "obs_id": 0}
        _cap_discovery(horizon)
        cpu, wall, phases = 0.0, 0.0, Counter()
        with open_store(target) as store:
            builder = SceneGraphBuilder(store)
            for revision, obs_id in [*horizons, (horizons[-1][0] if horizons else 0, 1 << 62)]:
                horizon.update(revision=revision, obs_id=max(obs_id, horizon["obs_id"]))
                c0, w0 = time.process_time(), time.perf_counter()
                report = builder.step()
                cpu, wall = cpu + time.process_time() - c0, wall + time.perf_counter() - w0
                phases.update(report.timings)
            with store.read() as conn:
                n_keyframes = int(conn.exec_driver_sql("SELECT count(*) FROM keyframes").scalar_one())
        digest, counts = _digest(target)
    finally:
        drop()
    return {"source": source, "keyframes": n_keyframes, "pose_revisions": len(horizons),
            "builder_cpu_ms_per_keyframe": round(1000 * cpu / max(1, n_keyframes), 1),
            "builder_wall_ms_per_keyframe": round(1000 * wall / max(1, n_keyframes), 1),
            "phase_ms_per_keyframe": {k: round(1000 * v / max(1, n_keyframes), 1) for k, v in phases.most_common()},
            "digest": digest, "rows": counts}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", help="a PostgreSQL database kept by bench.fleet --keep-db")
    parser.add_argument("--json", type=Path, help="also write the result here")
    args = parser.parse_args(argv)
    result = replay(args.source)
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
